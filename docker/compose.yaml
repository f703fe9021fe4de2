# The service plus a replay front-end on a private network.
#   docker compose -f docker/compose.yaml up --build
# The service port is published on the host's loopback only.
services:
  ngm:
    build:
      context: ..
      dockerfile: docker/Dockerfile.cpu
    command: ["serve", "--profile", "cpu", "--data-dir", "/data", "--map-id", "default"]
    volumes:
      - ngm-data:/data
    ports:
      - "127.0.0.1:7447:7447"
    networks: [ngm-net]
    healthcheck:
      test: ["CMD", "ngm-service", "status", "--connect", "tcp/127.0.0.1:7447", "--timeout", "3"]
      interval: 10s
      timeout: 5s
      retries: 12

  replay:
    build:
      context: ..
      dockerfile: docker/Dockerfile.cpu
    entrypoint: ["ngm-replay"]
    command: ["synthetic:apartment?seed=0&frames=300", "--connect", "tcp/ngm:7447",
              "--mesh-out", "/data/replay_mesh.ply"]
    volumes:
      - ngm-data:/data
    networks: [ngm-net]
    depends_on:
      ngm:
        condition: service_healthy

networks:
  # A private bridge: only the service's port is published, and on the host's loopback only.
  # (An `internal: true` network would also block that published port.)
  ngm-net: {}

volumes:
  ngm-data:
