# mu-planner behind a Zenoh router: the SECURE DEFAULT (TLS, user/password
# authentication, access control), every credential and key from Docker secrets.
#
#   sh docker/make-secrets.sh                                   # once: docker/secrets/
#   docker compose -f docker/compose.yaml up -d --build         # router + mu-service
#   docker compose -f docker/compose.yaml --profile loadtest up loadtest
#   docker compose -f docker/compose.yaml logs -f mu-service
#
# Robots connect to tls://<docker host>:7447 with their own identity (a copy of
# docker/secrets/robot-1.json5, with "router" resolving to this host, or
# --connect tls/<host>:7447) and the fleet CA.  What each identity may do is in
# docker/zenoh/router-secure.json5: robots only plan, read map info and check paths; only the mapper
# changes maps.  For a plain router on your own machine, with nothing of this, use the
# LOCAL DEVELOPMENT file instead: docker/compose.local-dev.yaml.
name: mu-planner

services:
  router:
    # the official Zenoh router (zenohd); keep its version in step with eclipse-zenoh
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    ports:
      - "7447:7447"
    volumes:
      - ./zenoh/router-secure.json5:/etc/zenoh/router.json5:ro
    secrets:
      - fleet-ca
      - router-cert
      - router-key
      - zenoh-users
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
    # a Zenoh client of the router, logged in as "planner" (its config is a secret)
    command:
      - --map
      - /srv/maps/cave.png
      - --map
      - /srv/maps/scattered.png
      - --zenoh-config
      - /run/secrets/mu-zenoh.json5
      - --replica-key
      - /run/secrets/replica-key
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
      - mu-state:/var/lib/mu/state
    secrets:
      - source: planner-zenoh
        target: mu-zenoh.json5
      - fleet-ca
      - replica-key
    restart: unless-stopped
    stop_signal: SIGTERM
    stop_grace_period: 30s

  loadtest:
    profiles: ["loadtest"]
    image: mu-planner:0.1.0
    depends_on:
      mu-service:
        condition: service_healthy
    # it changes the map (acknowledged updates): it logs in as the mapper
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
      - /run/secrets/mu-zenoh.json5
      - --wait
      - "60"
    secrets:
      - source: mapper-zenoh
        target: mu-zenoh.json5
      - fleet-ca
    healthcheck:
      disable: true

secrets:
  fleet-ca:
    file: ./secrets/fleet-ca.pem
  router-cert:
    file: ./secrets/router.pem
  router-key:
    file: ./secrets/router-key.pem
  zenoh-users:
    file: ./secrets/users.txt
  planner-zenoh:
    file: ./secrets/planner.json5
  mapper-zenoh:
    file: ./secrets/mapper.json5
  replica-key:
    file: ./secrets/replica.key

volumes:
  mu-state:
