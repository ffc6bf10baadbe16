# syntax=docker/dockerfile:1
# The edge process (`activeface edge`): ONNX Runtime on CPU, no torch, no pybullet, no dlib.
# Build from the repository root:
#   docker build -f deploy/docker/edge.Dockerfile -t activeface-edge:0.1.0 .
# For a Jetson GPU build see docs/deploy.md: this image carries the CPU onnxruntime from PyPI.
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# Builder: wheels for activeface[edge] and every dependency; the runtime installs offline.
FROM ${PYTHON_IMAGE} AS builder
WORKDIR /src
COPY . .
RUN pip wheel --no-cache-dir --disable-pip-version-check --wheel-dir /wheels ".[edge]"

FROM ${PYTHON_IMAGE} AS runtime
# A container is a long-running service: missions one after another, metrics always on (the
# HEALTHCHECK reads them), the shipped setup-1 policy unless ACTIVEFACE_POLICY says otherwise.
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    ACTIVEFACE_POLICY=/opt/activeface/models/policy-setup1.onnx \
    ACTIVEFACE_MISSIONS=0 \
    ACTIVEFACE_METRICS_PORT=9101
# The wheels are bind-mounted from the builder, not copied: they never become a layer here.
# activeface is pinned through its wheel file: the version is the one pyproject.toml builds.
RUN --mount=type=bind,from=builder,source=/wheels,target=/wheels \
    pip install --no-cache-dir --disable-pip-version-check --root-user-action=ignore \
        --no-index --find-links /wheels "$(ls /wheels/activeface-*.whl)[edge]" \
    && useradd --system --user-group --uid 10001 --no-log-init \
        --home-dir /var/lib/activeface --no-create-home --shell /usr/sbin/nologin activeface \
    && install -d -o activeface -g activeface -m 0750 /var/lib/activeface
# The policy's model card (.json) sits beside the .onnx: the controller reads both.
COPY models/ /opt/activeface/models/
COPY deploy/docker/healthcheck.py /opt/activeface/healthcheck.py
USER 10001:10001
WORKDIR /var/lib/activeface
EXPOSE 9101
HEALTHCHECK --interval=15s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "/opt/activeface/healthcheck.py", "edge"]
ENTRYPOINT ["activeface"]
CMD ["edge"]
