# The envdrop image, FROM scratch: deploy/build-image.sh fills rootfs/ with every binary,
# libtorch and exactly the shared libraries they load (read off ldd), so nothing is pulled.
FROM scratch
COPY rootfs/ /
COPY --chown=10001:10001 writable/ /
ENV PATH=/opt/envdrop/bin \
    OMP_NUM_THREADS=1 \
    RUST_LOG=info
USER 10001:10001
WORKDIR /data
# Ports: 50051 vln.v1.Rollout (learner), 50052 vln.v1.Speaker, 50053 vln.v1.Navigator,
# 9100 Prometheus metrics.
EXPOSE 50051 50052 50053 9100
CMD ["learner", "--help"]
