# syntax=docker/dockerfile:1
# The recognition service (`activeface server`). Build from the repository root:
#   docker build -f deploy/docker/server.Dockerfile -t activeface-server:0.1.0 .
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# Builder: wheels for activeface[server] and every dependency (face-recognition-models is an
# sdist and is built here), so the runtime stage installs offline and carries no build tools.
FROM ${PYTHON_IMAGE} AS builder
WORKDIR /src
COPY . .
RUN pip wheel --no-cache-dir --disable-pip-version-check --wheel-dir /wheels ".[server]"

FROM ${PYTHON_IMAGE} AS runtime
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    ACTIVEFACE_HOST=0.0.0.0 \
    ACTIVEFACE_PORT=8000 \
    ACTIVEFACE_DATA_DIR=/var/lib/activeface \
    ACTIVEFACE_CACHE_DIR=/var/cache/activeface
# The wheels are bind-mounted from the builder, not copied: they never become a layer here.
# activeface is pinned through its wheel file: the version is the one pyproject.toml builds.
RUN --mount=type=bind,from=builder,source=/wheels,target=/wheels \
    pip install --no-cache-dir --disable-pip-version-check --root-user-action=ignore \
        --no-index --find-links /wheels "$(ls /wheels/activeface-*.whl)[server]" \
    && useradd --system --user-group --uid 10001 --no-log-init \
        --home-dir /var/lib/activeface --no-create-home --shell /usr/sbin/nologin activeface \
    && install -d -o activeface -g activeface -m 0750 /var/lib/activeface /var/cache/activeface \
        /var/lib/activeface-keys
COPY deploy/docker/healthcheck.py /opt/activeface/healthcheck.py
USER 10001:10001
# Convert dlib's networks to ONNX now, as the service user (the cache holds a lock file it
# writes), so a container is ready in seconds instead of converting on every fresh start.
RUN activeface models convert
# The keys file of compose's replicas lives in /var/lib/activeface-keys (a volume they share);
# a fresh volume takes this folder's owner, so the service user can write it.
VOLUME ["/var/lib/activeface"]
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "/opt/activeface/healthcheck.py", "server"]
ENTRYPOINT ["activeface"]
CMD ["server"]
