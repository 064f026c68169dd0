# The shapepose job image: the training job (and, in later stages, the server) on any machine with
# Docker. The renderer and burn's wgpu backend use the host GPU through the Vulkan loader where one
# is passed in (e.g. `--gpus all` with the NVIDIA container toolkit); without one they fall back to
# Mesa's software Vulkan (lavapipe), which the image carries, and training uses burn's CPU backend.
#
#   docker build -t shapepose .
#   docker run --rm -v "$PWD/runs:/runs" -p 9100:9100 shapepose \
#       train --config config/can.toml --model vaesp --out /runs/can-vaesp --resume \
#       --metrics-addr 0.0.0.0:9100
#
# `--resume` makes a restarted container continue its run from the last checkpoint. `docker stop`
# (SIGTERM) lets the job finish its step and write a checkpoint first (well inside docker's 10 s
# grace period): tini, as PID 1, forwards the signal and reaps, and the job's own handlers act on it.

FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY src src
COPY shaders shaders
COPY config config
RUN cargo build --locked --bin shapepose && cp target/debug/shapepose /usr/local/bin/shapepose

FROM debian:bookworm-slim
RUN apt-get update \
    && apt-get install -y --no-install-recommends mesa-vulkan-drivers libvulkan1 ca-certificates tini \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /usr/local/bin/shapepose /usr/local/bin/shapepose
WORKDIR /app
COPY config config
COPY models models
ENV XDG_RUNTIME_DIR=/tmp/runtime RUST_LOG=info
RUN mkdir -m 700 /tmp/runtime
EXPOSE 9100
ENTRYPOINT ["/usr/bin/tini", "--", "shapepose"]
CMD ["pipeline", "--out", "/runs/pipeline"]
