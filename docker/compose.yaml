# The tile service with a shared cache, as several instances would run it:
#   docker compose -f docker/compose.yaml up --build
# serves the demo region on http://localhost:8080/ with the cache index in PostgreSQL
# (PostGIS image) and the tile bytes in MinIO (S3 API). Bulk-seed the region first, or
# alongside, with any number of queue workers:
#   docker compose -f docker/compose.yaml --profile seed up --scale seed=3 seed
# More server instances: put a load balancer in front and `--scale treeon=N` (drop the
# fixed host port then). To serve your own rasters, mount them and a config file with
# `[[datasets]]` and set TREEON_CONFIG (docs/operations.md lists every variable).
#
# Secrets come from the environment (or an .env file beside this one): POSTGRES_PASSWORD,
# MINIO_ROOT_USER, MINIO_ROOT_PASSWORD, TREEON_ADMIN_TOKEN; the defaults are for a local
# trial only. tests/e2e/test_docker.py runs the treeon and seed services' commands with this
# file's environment against a real PostgreSQL and an S3 server.

x-treeon: &treeon
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: treeon:latest
  environment: &treeon-env
    TREEON_DATA_DIR: /var/lib/treeon
    TREEON_LOG_FORMAT: json
    TREEON_CACHE_INDEX: postgres://treeon:${POSTGRES_PASSWORD:-treeon}@db:5432/treeon
    TREEON_CACHE_STORE: s3://treeon-cache/tiles
    AWS_ENDPOINT: http://minio:9000
    AWS_ALLOW_HTTP: "true"
    AWS_REGION: us-east-1
    AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER:-treeon}
    AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:-treeon-secret}
    # TREEON_CONFIG: /etc/treeon.toml
    # TREEON_MODEL: /opt/treeon/weights/local
  volumes:
    # The data dir (the demo region, made on first start): server and seeders must see the
    # rasters at the same path, which is part of the data version in the cache key.
    - treeon-data:/var/lib/treeon
    # - ./treeon.toml:/etc/treeon.toml:ro
    # - /srv/geodata:/data:ro
  depends_on:
    db:
      condition: service_healthy
    minio-init:
      condition: service_completed_successfully

services:
  treeon:
    <<: *treeon
    command: ["serve"]
    environment:
      <<: *treeon-env
      TREEON_LISTEN: 0.0.0.0:8080
      TREEON_ADMIN_TOKEN: ${TREEON_ADMIN_TOKEN:-}
    ports:
      - "8080:8080"
    restart: unless-stopped

  # Queue workers: each claims tiles from the seed_tiles table (FOR UPDATE SKIP LOCKED) and
  # stores them in the shared cache; a killed worker's tiles are taken over after the lease.
  seed:
    <<: *treeon
    profiles: ["seed"]
    # The image's HEALTHCHECK asks a server; a seeder is not one.
    healthcheck:
      disable: true
    command:
      - seed
      - --zoom
      - "17..19"
      - --formats
      - glb,laz,json
      - --queue
      - postgres://treeon:${POSTGRES_PASSWORD:-treeon}@db:5432/treeon
      - --lease
      - "600"

  db:
    image: postgis/postgis:15-3.4
    environment:
      POSTGRES_USER: treeon
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-treeon}
      POSTGRES_DB: treeon
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U treeon -d treeon"]
      interval: 5s
      timeout: 5s
      retries: 20
    volumes:
      - pg-data:/var/lib/postgresql/data
    restart: unless-stopped

  minio:
    image: minio/minio:latest
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-treeon}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-treeon-secret}
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 5s
      retries: 20
    volumes:
      - minio-data:/data
    restart: unless-stopped

  # Creates the bucket once MinIO is up, then exits.
  minio-init:
    image: minio/mc:latest
    depends_on:
      minio:
        condition: service_healthy
    entrypoint:
      - /bin/sh
      - -c
      - >-
        mc alias set local http://minio:9000 "$${MINIO_ROOT_USER}" "$${MINIO_ROOT_PASSWORD}" &&
        mc mb --ignore-existing local/treeon-cache
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-treeon}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-treeon-secret}

volumes:
  treeon-data:
  pg-data:
  minio-data:
