# Multi-stage build of the treeon server. Build from the repository root:
#   docker build -f docker/Dockerfile -t treeon .
# Run (demo region, state in a volume; the default command is `serve`, any other
# subcommand runs instead, e.g. `docker run … treeon seed --zoom 17..19`):
#   docker run -p 8080:8080 -v treeon-data:/var/lib/treeon treeon
# Own data: mount rasters and a config file, e.g.
#   docker run -p 8080:8080 -v /data:/data:ro -v $PWD/treeon.toml:/etc/treeon.toml:ro \
#     -e TREEON_CONFIG=/etc/treeon.toml treeon

# The map viewer (CesiumJS from npm, no CDN): built once, copied into the runtime image.
FROM debian:bookworm-slim AS viewer
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends nodejs npm ca-certificates \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src/viewer
COPY viewer/package.json viewer/package-lock.json ./
RUN npm ci --no-audit --no-fund --loglevel=error
COPY viewer/build.mjs ./
COPY viewer/src ./src
RUN node build.mjs /usr/share/treeon/viewer

FROM rust:1.95-bookworm AS build
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
      pkg-config libgdal-dev libproj-dev libclang-dev clang \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN cargo build --release --locked -p treeon-server -p treeon-trainer \
 && cp target/release/treeon target/release/treeon-train /usr/local/bin/

FROM debian:bookworm-slim
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
      libgdal32 libproj25 libvulkan1 ca-certificates curl \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --home /var/lib/treeon treeon \
 && mkdir -p /var/lib/treeon && chown treeon /var/lib/treeon
# The map viewer at http://localhost:8080/ (TREEON_VIEWER_DIR).
COPY --from=viewer /usr/share/treeon/viewer /usr/share/treeon/viewer
COPY --from=build /usr/local/bin/treeon /usr/local/bin/treeon-train /usr/local/bin/
# The trained weights that ship in the repository, served by default (TREEON_MODEL).
COPY --from=build /src/model/weights /opt/treeon/weights
USER treeon
ENV TREEON_LISTEN=0.0.0.0:8080 \
    TREEON_DATA_DIR=/var/lib/treeon \
    TREEON_MODEL=/opt/treeon/weights/local \
    TREEON_VIEWER_DIR=/usr/share/treeon/viewer \
    TREEON_LOG_FORMAT=json
EXPOSE 8080
VOLUME /var/lib/treeon
HEALTHCHECK --interval=30s --timeout=5s CMD curl -fsS http://127.0.0.1:8080/healthz || exit 1
ENTRYPOINT ["treeon"]
CMD ["serve"]
