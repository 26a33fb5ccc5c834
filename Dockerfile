# The modpkm-cnc REST job service:  docker build -t modpkm-cnc . && docker run -p 8000:8000 modpkm-cnc
# Jobs and results live in /data (mount a volume to keep them); set MODPKM_API_KEY to require a key.
FROM python:3.11.7-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MODPKM_MACHINES=/app/machines

WORKDIR /app
COPY pyproject.toml README.md LICENSE constraints.txt ./
COPY modpkm_cnc ./modpkm_cnc
COPY machines ./machines
RUN pip install -c constraints.txt ".[distributed]" \
    && useradd --create-home --uid 10001 modpkm \
    && mkdir /data && chown modpkm:modpkm /data

USER modpkm
# Compile the planner's numba kernels once, into the user's cache (the package folder is read-only).
RUN python -c "from modpkm_cnc.planning.kernels import warm; warm()"
VOLUME /data
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s \
    CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"
CMD ["modpkm-cnc", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
