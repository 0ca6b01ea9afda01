# stringpose service image: the router (`stringpose router`), emulator, core, API and viewer all run from it, one
# process per container. From the repository root:
#   DOCKER_BUILDKIT=1 docker build -f docker/Dockerfile -t stringpose:0.1.0 .
#   DOCKER_BUILDKIT=1 docker build -f docker/Dockerfile -t stringpose:0.1.0 --build-arg BASE_IMAGE=$(docker/base-image.sh) .
#       (no registry: a Debian bookworm python3 made with debootstrap; any image with python3 >= 3.11 and venv)
# Pip's index settings reach the build as build args when they are set (PIP_INDEX_URL, PIP_EXTRA_INDEX_URL,
# PIP_TRUSTED_HOST; docker/compose.yaml passes them on from the shell), and PIP_CERT's file as a build secret.
# BuildKit is needed (compose v2 uses it; plain `docker build` on Docker 20.10: DOCKER_BUILDKIT=1).
# The project is installed in place at /app (editable), so config/ (the geometry files the service reads next to
# its sources) is where the code looks for it; compose mounts the repository's config/ over it.
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}
ARG PIP_INDEX_URL
ARG PIP_EXTRA_INDEX_URL
ARG PIP_TRUSTED_HOST
ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    NUMBA_CACHE_DIR=/app/.numba-cache \
    PATH=/opt/stringpose/bin:$PATH
WORKDIR /app
# The dependencies first, from pyproject.toml alone: this layer is reused while they do not change. A CA bundle
# for pip (PIP_CERT on the host: a proxy that re-signs TLS) comes in as the build secret pip_cert, read during the
# install only and never stored in the image.
COPY pyproject.toml ./
RUN --mount=type=secret,id=pip_cert \
    if [ -s /run/secrets/pip_cert ]; then export PIP_CERT=/run/secrets/pip_cert; fi \
 && python3 -m venv /opt/stringpose \
 && python3 -c 'import tomllib; print("\n".join(tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]))' \
      > /tmp/requirements.txt \
 && pip install -r /tmp/requirements.txt "setuptools>=68" wheel \
 && rm /tmp/requirements.txt \
 && useradd --create-home --uid 10001 --user-group stringpose
COPY README.md ./
COPY service ./service
COPY clients ./clients
COPY config ./config
# the project itself, with the build tools installed above (no index needed: a source change rebuilds from here)
# (and its bytecode compiled now: PYTHONDONTWRITEBYTECODE keeps each process from caching it, so without this every
# start, a healthcheck's too, would compile the sources again)
RUN pip install --no-deps --no-build-isolation -e . \
 && python3 -m compileall -q service clients \
 && mkdir -p /app/var /app/.numba-cache \
 && chown stringpose:stringpose /app/var /app/.numba-cache
# /app/var: calibration store (var/calibrations) and API state (var/api); compose mounts a volume here
# (a new named volume takes this directory's owner, so the non-root user can write it).
USER stringpose
# numba's cache filled now, so every container starts warm: the core's kernels, as `stringpose core` loads them.
# Readable and writable by every user: compose runs the core as root without DAC_OVERRIDE (docker/compose.yaml).
RUN python3 -m stringpose.tools.compile_kernels && chmod -R a+rwX /app/.numba-cache
# The check follows the container's command: `stringpose core ...` checks the core's liveliness token,
# `stringpose api ...` GETs /healthz, `stringpose emulator ...` asks the board to identify (compose sets
# the same checks explicitly).
HEALTHCHECK --interval=10s --timeout=10s --start-period=30s --retries=3 CMD ["stringpose", "healthcheck", "auto"]
ENTRYPOINT ["stringpose"]
CMD ["--help"]
