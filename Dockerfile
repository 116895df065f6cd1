# softbody_server: the simulation server and its browser viewer in a container.
#
#   docker build -t softbody .
#   docker run --rm -p 8080:8080 softbody                 # then open http://localhost:8080
#   docker run --rm -p 8080:8080 softbody torus --resolution 12
#
# The server inside listens on 0.0.0.0 (every interface of the container); `-p 8080:8080`
# publishes it on the host. Use `-p 127.0.0.1:8080:8080` to keep it reachable from this host
# only (and an SSH tunnel from elsewhere). Nothing is downloaded at run time.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# Install the package the way the README does: `pip install .` from a checkout.
WORKDIR /src
COPY pyproject.toml README.md ./
COPY softbody_server ./softbody_server
COPY web_assets ./web_assets
RUN pip install . && rm -rf /src

# Run as an unprivileged user; numba caches compiled kernels in its home.
RUN useradd --create-home --uid 10001 softbody
USER softbody
WORKDIR /home/softbody
ENV NUMBA_CACHE_DIR=/home/softbody/.cache/numba
# Compile the kernels once at build time so a container starts serving in seconds.
RUN softbody serve --port 0 --native-port 0 --duration 0 --quiet

# 8080: the browser viewer. 8765: native clients, off by default here because on 0.0.0.0 they
# need a secret: `docker run -e SOFTBODY_TOKEN=... -p 8080:8080 -p 8765:8765 softbody
# --native-port 8765` turns them on.
EXPOSE 8080 8765
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/', timeout=4)" || exit 1

ENTRYPOINT ["softbody", "serve", "--host", "0.0.0.0", "--port", "8080", "--native-port", "0"]
CMD []
