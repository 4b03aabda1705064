# swarmd in a container: `docker build -t swarmd .` then `docker run --rm swarmd sim --help`.
# Minimal for now: the package and its defaults, run as an unprivileged user.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

COPY pyproject.toml README.md /src/
COPY swarmd/ /src/swarmd/
COPY transports/ /src/transports/
COPY plugins/ /src/plugins/
RUN pip install "/src[fast]" && rm -rf /src

# the commented default configuration and unit file
COPY etc/ /etc/swarmd/

RUN useradd --system --uid 10001 --user-group --create-home --home-dir /var/lib/swarmd swarmd
USER swarmd
WORKDIR /var/lib/swarmd

ENTRYPOINT ["swarmd"]
CMD ["--help"]
