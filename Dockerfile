# The estimation service: what `make run` installs (pip install ., no extras: no torch,
# no OpenDSS) and the shipped models, served by a non-root user.

FROM python:3.11-slim AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY grid ./grid
COPY training ./training
COPY service ./service
COPY dsse ./dsse
RUN python -m venv /opt/venv \
    && /opt/venv/bin/pip install --upgrade pip \
    && /opt/venv/bin/pip install .

FROM python:3.11-slim
RUN useradd --system --uid 10001 --user-group --no-create-home --shell /usr/sbin/nologin dsse
COPY --from=build /opt/venv /opt/venv
WORKDIR /app
COPY models ./models
# NUMBA_CACHE_DIR: the WLS and P2N2 kernels compile once (about 27 s and 3 s on a 2-core
# host, before the first feeder is ready) and are cached where the non-root user can
# write; later processes (the estimation worker) load them
ENV PATH=/opt/venv/bin:$PATH \
    DSSE_MODELS_DIR=/app/models \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    NUMBA_CACHE_DIR=/tmp/numba-cache
USER dsse
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=3s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status == 200 else 1)"]
CMD ["dsse", "serve", "--host", "0.0.0.0", "--port", "8000"]
