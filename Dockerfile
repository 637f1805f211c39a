# Images of the container route (docker-compose.yml; decisions in docs/containers.md).
#   --target app     the workbench: plant_server, controller_target and the hil CLI. One
#                    image for both programs, built once and shared by two services.
#   --target viewer  the rerun web viewer alone: the `rerun` binary of the same rerun-sdk
#                    wheel the programs use, on a small base; no Python packages.
# Plain Dockerfile syntax: builds with the classic builder of Debian's docker.io 20.10
# (docker-compose v1) and with BuildKit (docker compose v2).
#
# Build arguments:
#   BASE_IMAGE          base of the app image (needs python3 >= 3.11 with venv); default
#                       python:3.11-slim, or a local one from docker/base-image.sh
#   VIEWER_BASE_IMAGE   base of the viewer image (any glibc Linux with libudev1)
#   PIP_INDEX_URL, PIP_EXTRA_INDEX_URL   package index (mirror) for pip; empty = PyPI
#   EXTRA_CA_CERT       PEM text of extra certificate authorities that pip must trust (a
#                       TLS-intercepting proxy); files docker/ca/*.crt|*.pem are added too.
#                       Used in the build stage only: not in the images that run.
ARG BASE_IMAGE=python:3.11-slim
ARG VIEWER_BASE_IMAGE=debian:bookworm-slim

# ---------------------------------------------------------------- base: runtime libraries, user
FROM ${BASE_IMAGE} AS base
# Pinocchio's binary module links the OpenMP runtime, libgomp.so.1 (python:3.11-slim has
# none: "ImportError: libgomp.so.1"). A base that has it (docker/base-image.sh) needs no apt.
RUN set -eu; \
    if ! ldconfig -p | grep -q 'libgomp\.so\.1 '; then \
        apt-get update; \
        apt-get install -y --no-install-recommends libgomp1; \
        rm -rf /var/lib/apt/lists/*; \
    fi; \
    useradd --system --uid 10001 --user-group --create-home --home-dir /home/hil hil; \
    install -d -o hil -g hil /opt/hil

# ---------------------------------------------------------------- build: the venv, as user hil
FROM base AS build
ARG PIP_INDEX_URL=
ARG PIP_EXTRA_INDEX_URL=
ARG EXTRA_CA_CERT=
COPY docker/ca/ /tmp/ca/
COPY docker/pip-env.sh /tmp/pip-env.sh
USER hil
# Dependencies first (from pyproject.toml alone), so that a change to the sources or the
# README reuses this layer.
COPY --chown=hil:hil pyproject.toml /src/
RUN set -eu; . /tmp/pip-env.sh; \
    python3 -m venv /opt/hil; \
    python3 -c 'import tomllib; print("\n".join(tomllib.load(open("/src/pyproject.toml", "rb"))["project"]["dependencies"]))' > /tmp/requirements.txt; \
    /opt/hil/bin/pip install --no-cache-dir -r /tmp/requirements.txt
# The sources: the build context is an allowlist (.dockerignore), so "." is only the
# packages, pyproject.toml, README.md and docker/.
COPY --chown=hil:hil . /src/
RUN set -eu; . /tmp/pip-env.sh; \
    /opt/hil/bin/pip install --no-cache-dir --no-deps /src; \
    /opt/hil/bin/python -c 'import pinocchio, rerun, plant_server, controller_target, hil'

# ---------------------------------------------------------------- app
# Metadata first and the large copy last: on the vfs storage driver (a Docker engine without
# overlayfs) every instruction copies the whole file system of the layer below it.
FROM base AS app
COPY docker/healthcheck.py /usr/local/bin/hil-healthcheck
ENV PATH=/opt/hil/bin:$PATH PYTHONUNBUFFERED=1 MPLCONFIGDIR=/tmp/matplotlib
USER hil
WORKDIR /home/hil
ENTRYPOINT []
CMD ["hil", "--help"]
COPY --from=build /opt/hil /opt/hil

# ---------------------------------------------------------------- viewer
FROM ${VIEWER_BASE_IMAGE} AS viewer
RUN useradd --system --uid 10001 --user-group --create-home --home-dir /home/hil hil
USER hil
WORKDIR /home/hil
EXPOSE 9090 9876
ENTRYPOINT ["rerun"]
CMD ["--serve-web", "--bind", "0.0.0.0", "--web-viewer-port", "9090", "--port", "9876"]
COPY --from=build /opt/hil/lib/python3*/site-packages/rerun_cli/rerun /usr/local/bin/rerun
