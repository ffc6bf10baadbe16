# syntax=docker/dockerfile:1
# The simulated drone (`activeface sim --drone ID`): PyBullet TinyRenderer, no GPU needed.
# Build from the repository root:
#   docker build -f deploy/docker/sim.Dockerfile -t activeface-sim:0.1.0 .
ARG PYTHON_IMAGE=python:3.11-slim-bookworm
# torch is pinned by the sim extra (anny needs it). PyPI's Linux torch wheel is the CUDA build
# and pulls several GB of nvidia-* wheels; PyTorch's CPU index serves the same version as
# "+cpu" (about 200 MB). Asking for the +cpu local version makes pip take it from that index.
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG TORCH_VERSION=2.13.0+cpu
# The people the drone flies around: seeded and deterministic (see docs/humans.md).
ARG PEOPLE_SEED=1
ARG PEOPLE_COUNT=2

# Builder: wheels for activeface[sim,server] and every dependency. The server extra is needed
# only to build the people (their faces are screened with the real recognizer); the runtime
# stage installs the sim extra alone.
FROM ${PYTHON_IMAGE} AS builder
ARG TORCH_INDEX
ARG TORCH_VERSION
WORKDIR /src
COPY . .
RUN pip wheel --no-cache-dir --disable-pip-version-check --wheel-dir /wheels \
        --extra-index-url "${TORCH_INDEX}" "torch==${TORCH_VERSION}" ".[sim,server]"

# People: generated once at build time, only their exported files go on (OBJ, PNG, card).
FROM ${PYTHON_IMAGE} AS people
ARG TORCH_VERSION
ARG PEOPLE_SEED
ARG PEOPLE_COUNT
RUN --mount=type=bind,from=builder,source=/wheels,target=/wheels \
    pip install --no-cache-dir --disable-pip-version-check --root-user-action=ignore \
        --no-index --find-links /wheels \
        "torch==${TORCH_VERSION}" "$(ls /wheels/activeface-*.whl)[sim,server]"
RUN activeface humans build --count "${PEOPLE_COUNT}" --seed "${PEOPLE_SEED}" --out /people

FROM ${PYTHON_IMAGE} AS runtime
ARG TORCH_VERSION
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    MPLCONFIGDIR=/tmp/matplotlib
# The wheels are bind-mounted from the builder, not copied: they never become a layer here.
RUN --mount=type=bind,from=builder,source=/wheels,target=/wheels \
    pip install --no-cache-dir --disable-pip-version-check --root-user-action=ignore \
        --no-index --find-links /wheels \
        "torch==${TORCH_VERSION}" "$(ls /wheels/activeface-*.whl)[sim]" \
    && useradd --system --user-group --uid 10001 --no-log-init \
        --home-dir /var/lib/activeface --no-create-home --shell /usr/sbin/nologin activeface \
    && install -d -o activeface -g activeface -m 0750 /var/lib/activeface
COPY --from=people /people /opt/activeface/people
COPY deploy/docker/healthcheck.py /opt/activeface/healthcheck.py
USER 10001:10001
WORKDIR /var/lib/activeface
# No port: the drone speaks Zenoh only (client of a router, or a peer: see deploy/zenoh/).
HEALTHCHECK --interval=30s --timeout=10s --start-period=60s --retries=3 \
    CMD ["python", "/opt/activeface/healthcheck.py", "--timeout-s", "5", "sim"]
ENTRYPOINT ["activeface"]
CMD ["sim", "--drone", "sim0", "--human", "/opt/activeface/people/seed_1", "--person", "0"]
