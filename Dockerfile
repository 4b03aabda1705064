# swarmd in a container. Build from the repository: `docker build -t swarmd:local .`
# Run one drone: mount its config (and mission) at /config, its records at /records:
#   docker run --rm -v "$PWD/etc:/config:ro" -v swarmd-records:/records swarmd:local \
#       run --config /config/compose/drone1.toml
# etc/compose.yaml runs three of them. tests/unit/test_container_files.py checks this file;
# no container engine ran it here (see the README).

# ---- build: a virtual environment with swarmd and its dependencies (a compiler only here)
FROM python:3.11-slim AS build
ENV PYTHONDONTWRITEBYTECODE=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
# for any dependency without a wheel for this platform (e.g. arm64 companions)
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY pyproject.toml README.md ./
COPY swarmd/ swarmd/
COPY transports/ transports/
COPY plugins/ plugins/
RUN python -m venv /opt/swarmd && /opt/swarmd/bin/pip install ".[fast]"

# ---- runtime: the same slim base, the venv, no compiler, an unprivileged user
FROM python:3.11-slim
ENV PATH=/opt/swarmd/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    SWARMD_CONTROL_SOCKET=/tmp/swarmd.sock \
    SWARMD_RECORDING_PATH=/records/{drone}-{start}.mcap
COPY --from=build /opt/swarmd /opt/swarmd
# the commented example configs and missions, for reference (mount your own at /config)
COPY etc/ /usr/share/swarmd/etc/
RUN useradd --system --uid 10001 --user-group --no-create-home --home-dir /records \
        --shell /usr/sbin/nologin swarmd \
    && mkdir -p /config /records \
    && chown swarmd:swarmd /records
VOLUME ["/records"]
USER 10001:10001
WORKDIR /records
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
    CMD ["swarmd", "ctl", "--socket", "/tmp/swarmd.sock", "--timeout", "3", "status"]
ENTRYPOINT ["swarmd"]
CMD ["run", "--config", "/config/swarmd.toml"]
