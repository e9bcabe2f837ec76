# The pose service image: `iik serve` with the shipped models, as a non-root user.
#
#   docker build -t iik .                      # public base image, dependencies from the index
#   docker run --rm -p 8000:8000 iik           # serves on port 8000; `--workers N` may follow
#
# Build arguments:
#   BASE    the Python base image (default python:3.11-slim); any Debian-like image with
#           python3 and its venv module works, e.g. one made locally.
#   WHEELS  a directory inside the build context holding wheels of the project and all its
#           dependencies (`pip wheel . -w build/wheelhouse`); when given, nothing is downloaded.
ARG BASE=python:3.11-slim

# --- build: a virtual environment with the project installed -----------------------------------
FROM ${BASE} AS build
ARG WHEELS=
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PYTHONDONTWRITEBYTECODE=1
COPY . /src
RUN python3 -m venv /opt/venv \
 && if [ -n "$WHEELS" ]; then \
        /opt/venv/bin/python -m pip install --no-index --find-links "/src/$WHEELS" iik; \
    else \
        /opt/venv/bin/python -m pip install /src; \
    fi \
 && /opt/venv/bin/iik serve --help > /dev/null

# --- runtime ------------------------------------------------------------------------------------
FROM ${BASE}
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    IIK_MODELS_DIR=/opt/iik/models \
    IIK_HOST=0.0.0.0 \
    IIK_PORT=8000 \
    NUMBA_CACHE_DIR=/opt/iik/numba-cache
RUN groupadd --system --gid 10001 iik \
 && useradd --system --uid 10001 --gid iik --home-dir /opt/iik --no-create-home --shell /usr/sbin/nologin iik \
 && mkdir -p /opt/iik/numba-cache \
 && chown iik:iik /opt/iik/numba-cache
COPY --from=build /opt/venv /opt/venv
COPY models/ /opt/iik/models/
WORKDIR /opt/iik
USER iik
# Compile every numerical kernel now, into the image's numba cache: a container then starts in
# about a second, its background warm-up reading the cache in a fraction of one, instead of
# compiling for half a minute. (On a CPU unlike the build machine's numba recompiles once and
# caches again; the directory stays writable for that.)
RUN python -c "from service.registry import ModelRegistry; r = ModelRegistry.load('/opt/iik/models'); assert r.entries; r.warm_up()"
EXPOSE 8000
# Healthy = alive (/healthz) and ready (/readyz: at least one model loaded, 503 otherwise).
# Python, not curl: slim images have no curl. urlopen raises on any non-2xx answer.
HEALTHCHECK --interval=15s --timeout=3s --start-period=120s --retries=3 \
    CMD python -c "import os, urllib.request; [urllib.request.urlopen('http://127.0.0.1:%s%s' % (os.environ.get('IIK_PORT', '8000'), p), timeout=1) for p in ('/healthz', '/readyz')]" || exit 1
ENTRYPOINT ["iik", "serve"]
