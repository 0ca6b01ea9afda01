# stringpose service image: emulator, core, API and viewer all run from it (one process per container).
#   docker build -f docker/Dockerfile -t stringpose:0.1.0 .        (from the repository root)
# The project is installed in place at /app (editable), so config/ (the geometry files the service reads
# next to its sources) is where the code looks for it; compose mounts the repository's config/ over it.
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    NUMBA_CACHE_DIR=/tmp/numba-cache
WORKDIR /app
COPY pyproject.toml README.md ./
COPY service ./service
COPY clients ./clients
COPY config ./config
RUN pip install -e . \
 && useradd --create-home --uid 10001 --user-group stringpose \
 && mkdir -p /app/var \
 && chown stringpose:stringpose /app/var
# /app/var: calibration store (var/calibrations) and API state (var/api); compose mounts a volume here
# (a new named volume takes this directory's owner, so the non-root user can write it).
USER stringpose
# The check follows the container's command: `stringpose core ...` checks the core's liveliness token,
# `stringpose api ...` GETs /healthz, `stringpose emulator ...` asks the board to identify (compose sets
# the same checks explicitly).
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 CMD ["stringpose", "healthcheck", "auto"]
ENTRYPOINT ["stringpose"]
CMD ["--help"]
