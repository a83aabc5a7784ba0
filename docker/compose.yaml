# docker compose -f docker/compose.yaml up --build
# Serves the demo region on http://localhost:8080/ (state in the treeon-data volume).
# To serve your own rasters, mount them and a config file and set TREEON_CONFIG.
services:
  treeon:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    ports:
      - "8080:8080"
    environment:
      TREEON_LISTEN: 0.0.0.0:8080
      TREEON_DATA_DIR: /var/lib/treeon
      TREEON_LOG_FORMAT: json
      # TREEON_CONFIG: /etc/treeon.toml
    volumes:
      - treeon-data:/var/lib/treeon
      # - ./treeon.toml:/etc/treeon.toml:ro
      # - /srv/geodata:/data:ro
    restart: unless-stopped
volumes:
  treeon-data:
