# One image for every AgentVLN process; docker-compose.yml picks the command (`agentvln ...`).
# The same commands run as local processes in the tests (tests/test_packaging.py checks them).
#
# x86-64: docker compose build. Jetson (arm64, L4T): build on the device from an L4T base that has
# Python 3.10+ and pip, keeping its CUDA torch (docs/deployment.md):
#   docker build --build-arg BASE_IMAGE=dustynv/l4t-pytorch:r36.4.0 -t agentvln:latest .
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}
# extras to install, e.g. "[vlm]" for the transformers backend (pins the CPU torch: not on Jetson)
ARG EXTRAS=""

ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1
WORKDIR /opt/agentvln

# Mesa's EGL and OSMesa: the simulator renders headless on the CPU (or a GPU's EGL when present).
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libgl1-mesa-dri libosmesa6 \
    && rm -rf /var/lib/apt/lists/*

# Dependencies first, so source edits do not reinstall them.
COPY pyproject.toml setup.py README.md ./
COPY shared/__init__.py shared/__init__.py
COPY services/__init__.py services/__init__.py
COPY cli/__init__.py cli/__init__.py
COPY evaluation/__init__.py evaluation/__init__.py
COPY dataset/__init__.py dataset/__init__.py
COPY training/__init__.py training/__init__.py
RUN pip install ".${EXTRAS}"

COPY shared shared
COPY services services
COPY cli cli
COPY evaluation evaluation
COPY dataset dataset
COPY training training
COPY examples examples
RUN pip install --no-deps . && agentvln --version

# Every process joins the router service of docker-compose.yml unless told otherwise.
ENV AGENTVLN_ZENOH_CONNECT=tcp/router:7447
EXPOSE 8080
ENTRYPOINT ["agentvln"]
CMD ["--help"]
