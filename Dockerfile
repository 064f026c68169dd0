# The shapepose image: the training job and the HTTP server, on any machine with a container
# engine. The entrypoint is `shapepose`:
#
#   docker build -t shapepose:0.1.0 .
#   docker run --rm -v "$PWD/runs:/runs" shapepose:0.1.0 \
#       train --config config/bottle.toml --model vaesp --out /runs/bottle-vaesp --resume
#   docker run --rm -v "$PWD/runs:/runs" -p 8080:8080 shapepose:0.1.0 \
#       serve --runs /runs --addr 0.0.0.0:8080
#
# Without a GPU, the renderer (and burn's wgpu backend) run on Mesa's software Vulkan (lavapipe),
# which the image carries; with the NVIDIA container toolkit (`docker run --gpus all`, or the
# nvidia runtime on a cluster) the Vulkan loader finds the host's GPU driver instead.
# `--resume` makes a restarted training container continue its run from the last checkpoint.
# `docker stop` (SIGTERM) lets training finish its step and checkpoint, and lets the server answer
# the requests in flight, before they exit; tini, as PID 1, forwards signals and reaps.
#
# The runtime stage's packages come from scripts/setup --runtime, a subset of what CI installs with
# the same script, so CI proves them; the build stage needs only the Rust image's toolchain.

FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto proto
COPY src src
COPY shaders shaders
COPY config config
# The tests' profile is the build's profile (see Cargo.toml): one build serves both.
RUN cargo build --locked --bin shapepose && cp target/debug/shapepose /usr/local/bin/shapepose

FROM debian:bookworm-slim
COPY scripts/setup /usr/local/lib/shapepose/setup
RUN bash /usr/local/lib/shapepose/setup --runtime && rm -rf /var/lib/apt/lists/*
COPY --from=build /usr/local/bin/shapepose /usr/local/bin/shapepose
WORKDIR /app
COPY config config
COPY models models
COPY meshes meshes
# Not root: a numeric user, so that Kubernetes' runAsNonRoot can check it. The runs folder it
# writes is a volume; the runtime folder is created (mode 0700) by the binary when missing, e.g.
# on the emptyDir a read-only root filesystem needs at /tmp.
RUN useradd --system --uid 10001 --user-group --home-dir /app --no-create-home shapepose
ENV XDG_RUNTIME_DIR=/tmp/runtime XDG_CACHE_HOME=/tmp/cache RUST_LOG=info
USER 10001:10001
# 8080: the server; 9100: a training job's --metrics-addr.
EXPOSE 8080 9100
ENTRYPOINT ["/usr/bin/tini", "--", "shapepose"]
CMD ["serve", "--runs", "/app/models", "--addr", "0.0.0.0:8080"]
