# softbody_server: the simulation server and its browser viewer in a container.
#
#   docker build -t softbody .
#   docker run --rm -p 8080:8080 softbody                 # then open http://localhost:8080
#   docker run --rm -p 8080:8080 softbody torus --resolution 12
#
# The server inside listens on 0.0.0.0 (every interface of the container); `-p 8080:8080`
# publishes it on the host. Use `-p 127.0.0.1:8080:8080` to keep it reachable from this host
# only (and an SSH tunnel from elsewhere). Nothing is downloaded at run time.
#
# BASE_IMAGE: a Debian-based image with Python >= 3.11 and pip (the default is what users get;
# ../shared/tools/container-check builds on one it makes locally). Both stages use it.
ARG BASE_IMAGE=python:3.11-slim

# ---- build: install into a venv, then drop what the server never loads ----------------------
FROM ${BASE_IMAGE} AS build
ENV PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
RUN apt-get update -q && apt-get install -y -q --no-install-recommends binutils
WORKDIR /src
COPY pyproject.toml README.md ./
COPY softbody_server ./softbody_server
COPY web_assets ./web_assets
# `pip install .` as the README does, without the `study` extra (matplotlib: the studies are not
# part of the server). --no-compile: no bytecode for all of scipy, numba, llvmlite (~125 MB); the
# final stage writes it for the modules serving imports. Then: the test suites wheels ship, and
# debug info (zstandard's two backends carry 22 MB of it; llvmlite's static symbol table is 19 MB:
# it is loaded through its dynamic symbols only).
RUN python -m venv --without-pip /opt/softbody \
 && pip --python /opt/softbody/bin/python install --no-compile . \
 && site=$(/opt/softbody/bin/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])") \
 && find "$site" -mindepth 2 -type d -name tests -prune -exec rm -rf {} + \
 && find "$site" -type f \( -name '*.so' -o -name '*.so.*' \) | while read -r f; do \
        if readelf -S "$f" 2>/dev/null | grep -q '\.debug_'; then strip --strip-debug "$f"; fi; \
    done \
 && strip --strip-unneeded "$site"/llvmlite/binding/libllvmlite.so

# ---- the image: the base plus that venv --------------------------------------------------------
FROM ${BASE_IMAGE}
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/softbody/bin:$PATH
COPY --from=build /opt/softbody /opt/softbody

# Run as an unprivileged user; numba caches compiled kernels in its home.
RUN useradd --create-home --uid 10001 softbody
WORKDIR /home/softbody
ENV NUMBA_CACHE_DIR=/home/softbody/.cache/numba
# Compile the kernels once at build time so a container starts serving in seconds; this once,
# also write the bytecode of every module serving imports (it halves the start time), and check
# that the stripped libraries still load.
RUN PYTHONDONTWRITEBYTECODE= softbody serve --port 0 --native-port 0 --duration 0 --quiet \
 && python -c "import zstandard, PIL.Image, lxml.etree, networkx, scipy.spatial; \
zstandard.ZstdCompressor().compress(b'x'); scipy.spatial.cKDTree([[0.0, 0.0, 0.0]]).query([0.0] * 3)" \
 && chown -R softbody:softbody /home/softbody/.cache \
 && rm -rf /tmp/*
USER softbody

# 8080: the browser viewer. 8765: native clients, off by default here because on 0.0.0.0 they
# need a secret: `docker run -e SOFTBODY_TOKEN=... -p 8080:8080 -p 8765:8765 softbody
# --native-port 8765` turns them on.
EXPOSE 8080 8765
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/', timeout=4)" || exit 1

ENTRYPOINT ["softbody", "serve", "--host", "0.0.0.0", "--port", "8080", "--native-port", "0"]
CMD []
