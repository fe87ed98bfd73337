# The learner and the rollout-worker images: the release `crl` binary over a Debian base.
# Built from the context that deploy/build.sh assembles (the binary and the configs), so no
# Rust toolchain or registry is needed inside the build.
ARG BASE_IMAGE=debian:bookworm-slim
FROM ${BASE_IMAGE} AS runtime
COPY crl /usr/local/bin/crl
COPY configs/ /etc/crl/
WORKDIR /runs
ENV RUST_LOG=info

FROM runtime AS learner
EXPOSE 50051 9464
VOLUME /runs
HEALTHCHECK --interval=5s --timeout=4s --start-period=10s --retries=3 CMD ["crl", "query", "--learner", "http://127.0.0.1:50051", "health"]
ENTRYPOINT ["crl", "learner"]

FROM runtime AS rollout-worker
ENTRYPOINT ["crl", "rollout-worker"]
