# LOCAL DEVELOPMENT ONLY: a plain Zenoh router with NO authentication, NO encryption
# and NO access control, published on 127.0.0.1 only.  Anyone who can reach it can
# change every map.  For anything else use docker/compose.yaml (TLS, ACL, secrets).
#
#   docker compose -f docker/compose.local-dev.yaml up -d --build
#   mu-plan --connect tcp/localhost:7447 --map cave --start 45,10 --goal 10,53
#   docker compose -f docker/compose.local-dev.yaml --profile loadtest up loadtest
name: mu-planner-local-dev

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    ports:
      - "127.0.0.1:7447:7447"
    volumes:
      - ./zenoh/router.json5:/etc/zenoh/router.json5:ro
    environment:
      RUST_LOG: info
    restart: unless-stopped

  mu-service:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: mu-planner:0.1.0
    depends_on:
      - router
    command:
      - --map
      - /srv/maps/cave.png
      - --map
      - /srv/maps/scattered.png
      - --zenoh-config
      - /run/secrets/mu-zenoh.json5
      - --state-dir
      - /var/lib/mu/state
      - --workers
      - "2"
    environment:
      MU_HEALTH_MAP: cave
    volumes:
      - ../maps:/srv/maps:ro
      - ./zenoh/service.json5:/run/secrets/mu-zenoh.json5:ro
      - mu-state-dev:/var/lib/mu/state
    restart: unless-stopped
    stop_signal: SIGTERM
    stop_grace_period: 30s

  loadtest:
    profiles: ["loadtest"]
    image: mu-planner:0.1.0
    depends_on:
      mu-service:
        condition: service_healthy
    entrypoint: ["mu-loadtest"]
    command: ["--map", "cave", "--robots", "200", "--duration", "60", "--rate", "5", "--update-rate", "1",
              "--zenoh-config", "/run/secrets/mu-zenoh.json5", "--wait", "60"]
    volumes:
      - ./zenoh/robot.json5:/run/secrets/mu-zenoh.json5:ro
    healthcheck:
      disable: true

volumes:
  mu-state-dev:
