# syntax=docker/dockerfile:1
# mu-planner service image: multi-stage, non-root, health-checked.
#
#   docker build -f docker/Dockerfile -t mu-planner:0.1.0 .        # from the repository root
#   sh docker/make-secrets.sh && docker compose -f docker/compose.yaml up -d   # router + service
#
# Stage 1 builds a wheel of the three packages (mu_schemas, mu_service, mu_client) and
# the wheels of their dependencies; stage 2 installs them into a slim runtime with no
# compiler, no pip cache and no source tree.

ARG PYTHON=3.11

FROM python:${PYTHON}-slim AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY schemas/ schemas/
COPY service/ service/
COPY client/ client/
RUN pip wheel --wheel-dir /wheels .

FROM python:${PYTHON}-slim AS runtime
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 \
    # numba compiles the planner's kernels on first use; keep its cache writable
    NUMBA_CACHE_DIR=/tmp/numba-cache \
    # the Zenoh config (with this identity's credentials) is mounted, never baked in:
    # a Docker secret in docker/compose.yaml, a plain mounted file in compose.local-dev.yaml
    MU_ZENOH_CONFIG=/run/secrets/mu-zenoh.json5
RUN --mount=type=bind,from=build,source=/wheels,target=/wheels \
    pip install --no-index --find-links /wheels mu-planner \
 && groupadd --system --gid 10001 mu \
 && useradd --system --uid 10001 --gid mu --home-dir /var/lib/mu --shell /usr/sbin/nologin mu \
 && mkdir -p /var/lib/mu/state /srv/maps /etc/mu \
 && chown -R mu:mu /var/lib/mu
# Example maps; compose mounts the real ones over them.  No credentials, keys or Zenoh
# config in the image.
COPY maps/ /srv/maps/
USER mu:mu
WORKDIR /var/lib/mu
VOLUME ["/var/lib/mu/state"]
# Healthy once this container's service answers mu/status through the router with the
# map it serves (mu-plan --check exits 0, else 3).  The first factorization of a big
# map can take a while: hence the start period.
HEALTHCHECK --interval=15s --timeout=10s --start-period=120s --retries=3 \
    CMD ["sh", "-c", "mu-plan --check --map \"${MU_HEALTH_MAP:-cave}\" --zenoh-config \"$MU_ZENOH_CONFIG\" --timeout 5 --wait 5"]
ENTRYPOINT ["mu-service"]
CMD ["--map", "/srv/maps/cave.png", "--zenoh-config", "/run/secrets/mu-zenoh.json5", "--state-dir", "/var/lib/mu/state"]
