# mu-planner next to a Zenoh router.
#
#   docker compose -f docker/compose.yaml up -d --build            # router + mu-service
#   docker compose -f docker/compose.yaml --profile loadtest up loadtest
#   docker compose -f docker/compose.yaml logs -f mu-service
#
# Robots connect to the router: tcp/<docker host>:7447 (see docker/zenoh/robot.json5).
# For user/password, mutual TLS or access control, mount router-usrpwd.json5,
# router-tls.json5 or router-acl.json5 (and the matching client-*.json5) instead.
name: mu-planner

services:
  router:
    # the official Zenoh router (zenohd); keep its version in step with eclipse-zenoh
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    ports:
      - "7447:7447"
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
    # a Zenoh client of the router (service.json5 connects to tcp/router:7447)
    command:
      - --map
      - /srv/maps/cave.png
      - --map
      - /srv/maps/scattered.png
      - --zenoh-config
      - /etc/mu/zenoh.json5
      - --state-dir
      - /var/lib/mu/state
      - --workers
      - "2"
      - --cache-mb
      - "256"
    environment:
      MU_HEALTH_MAP: cave
    volumes:
      - ../maps:/srv/maps:ro
      - ./zenoh/service.json5:/etc/mu/zenoh.json5:ro
      - mu-state:/var/lib/mu/state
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
    command:
      - --map
      - cave
      - --robots
      - "200"
      - --duration
      - "60"
      - --rate
      - "5"
      - --update-rate
      - "1"
      - --zenoh-config
      - /etc/mu/zenoh.json5
      - --wait
      - "60"
    volumes:
      - ../maps:/srv/maps:ro
      - ./zenoh/robot.json5:/etc/mu/zenoh.json5:ro
    healthcheck:
      disable: true

volumes:
  mu-state:
