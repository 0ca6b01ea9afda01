# stringpose service image: emulator, core, API and viewer all run from it (one process per container).
FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY service ./service
COPY clients ./clients
COPY config ./config
RUN pip install --no-cache-dir --prefix=/install .

FROM python:3.11-slim
RUN useradd --create-home --uid 10001 stringpose
COPY --from=build /install /usr/local
COPY --chown=stringpose:stringpose config /app/config
WORKDIR /app
USER stringpose
ENV PYTHONUNBUFFERED=1 \
    NUMBA_CACHE_DIR=/tmp/numba-cache \
    STRINGPOSE_CONFIG=/app/config/stringpose.yaml
# Each service overrides the command; the healthcheck asks the process's own health probe.
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 CMD ["stringpose", "healthcheck"]
ENTRYPOINT ["stringpose"]
CMD ["--help"]
