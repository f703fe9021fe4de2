# The service plus a replay front-end on a private network.
#   docker compose -f docker/compose.yaml up --build
# The service port is published on the host's loopback only.
services:
  ngm:
    build:
      context: ..
      dockerfile: docker/Dockerfile.cpu
    # --insecure: the service listens on the private network below without authentication,
    # so any container on ngm-net may send keyframes or reset the map. It is here because
    # ngm-replay has no credential options yet. To require users instead, drop --insecure and
    # give the service a users file (user:password lines; docs/deployment.md, "Docker"):
    #   environment:
    #     NGM_TRANSPORT__AUTH: '{"dictionary_file": "/run/secrets/ngm_users"}'
    #   secrets: [ngm_users]
    # (and the top-level `secrets: {ngm_users: {file: ./users.txt}}`).
    command: ["serve", "--profile", "cpu", "--data-dir", "/data", "--map-id", "default",
              "--insecure"]
    # exit 70 after a device fault (docs/deployment.md, "Restarts"): restart, the log replays
    restart: on-failure
    # the final checkpoint may take a while on a big map (engine.stop_timeout_s, 20 s, bounds
    # it; the log keeps the data): more than Docker's default 10 s before SIGKILL
    stop_grace_period: 30s
    volumes:
      - ngm-data:/data
      # compiled kernels (numba's are loaded with pickle): mounted by the service only; a new
      # volume starts with what `ngm-service warm-up` compiled into the image
      - ngm-kernel-cache:/home/ngm/.cache/ngm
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
              "--mesh-out", "/out/replay_mesh.ply"]
    volumes:
      # its own volume: the replay never sees the service's data (log, checkpoints)
      - replay-out:/out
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
  ngm-kernel-cache:
  replay-out:
