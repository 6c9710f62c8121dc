# slam-service: the embedded service (SQLite + files under /data, one worker process per live session).
#   docker build -t slam-service .
#   docker run -p 8000:8000 -v slam-data:/data slam-service
# Build stage: wheels of the project and its dependencies; runtime stage: only what runs.
# BASE_IMAGE: the official image by default; another Python 3.11 on Debian bookworm where Docker Hub is
# out of reach (benchmarks/RESULTS.md, "The container image", says how the image was built here).
ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE} AS build
WORKDIR /src
# the same lock as `make`: uv (pinned with hashes) installs uv.lock's exact versions into /opt/venv
COPY tools/requirements-uv.txt ./tools/
RUN pip install --no-cache-dir --require-hashes -r tools/requirements-uv.txt
ENV UV_PROJECT_ENVIRONMENT=/opt/venv UV_PYTHON_DOWNLOADS=never UV_COMPILE_BYTECODE=1 UV_LINK_MODE=copy
COPY pyproject.toml uv.lock README.md ./
RUN uv sync --frozen --no-dev --no-editable --no-install-project
COPY slam_service ./slam_service
COPY api ./api
RUN uv sync --frozen --no-dev --no-editable

FROM ${BASE_IMAGE}
# libgomp1: OpenMP runtime used by the OpenCV / GTSAM / pycolmap wheels
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --create-home --uid 10001 --shell /usr/sbin/nologin slam \
    && mkdir /data && chown slam:slam /data
COPY --from=build /opt/venv /opt/venv
# OpenCV reads the pixel limit once at import (an empty value would abort): set it for the workers.
ENV PATH=/opt/venv/bin:$PATH \
    OPENCV_IO_MAX_IMAGE_PIXELS=40000000 \
    SLAM_SERVICE_DATA_DIR=/data \
    PYTHONUNBUFFERED=1
USER slam
WORKDIR /home/slam
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"]
CMD ["slam-service", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
