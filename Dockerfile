# One image for every AgentVLN process; docker-compose.yml picks the command (`agentvln ...`).
# The same commands run as local processes in the tests (tests/test_packaging.py checks them), and
# tests/deploy/test_compose.py builds this image and runs the whole compose file under Docker.
#
#   docker build --network host -t agentvln:latest .
#
# Offline or air-gapped (no image registry): docker/build-debian-base.sh makes a Debian bookworm
# base from Debian's packages; pass it as BASE_IMAGE (docs/deployment.md).
# Jetson (arm64, L4T): Dockerfile.jetson.
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}
# extras to install, e.g. "[vlm]" for the transformers backend. torch is pinned to 2.13.0; for its
# CPU build (not PyPI's multi-GB CUDA build) also pass
#   --build-arg PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG EXTRAS=""
ARG PIP_EXTRA_INDEX_URL=""

ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONUNBUFFERED=1
WORKDIR /opt/agentvln

# Mesa's EGL and OSMesa: the simulator renders headless on the CPU (or a GPU's EGL when present).
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libgl1-mesa-dri libosmesa6 \
    && rm -rf /var/lib/apt/lists/* /var/cache/apt/archives/*.deb

# The services run as this unprivileged user; /data is the gateway's volume (a named volume takes
# the ownership of the folder it is mounted on when it is first created).
RUN useradd --system --uid 10001 --user-group --create-home --home-dir /home/agentvln agentvln \
    && mkdir -p /data && chown agentvln:agentvln /data && chmod 0700 /data

# Dependencies first, at the versions CI tested (constraints.txt), so source edits do not
# reinstall them.
COPY pyproject.toml setup.py README.md constraints.txt ./
COPY shared/__init__.py shared/__init__.py
COPY services/__init__.py services/__init__.py
COPY cli/__init__.py cli/__init__.py
COPY evaluation/__init__.py evaluation/__init__.py
COPY dataset/__init__.py dataset/__init__.py
COPY training/__init__.py training/__init__.py
RUN pip install -c constraints.txt ".${EXTRAS}"

# The project itself, as a regular (non-editable) install: what users get from a wheel. pip
# byte-compiles it (and every dependency) here, so processes of the read-only user start fast.
COPY shared shared
COPY services services
COPY cli cli
COPY evaluation evaluation
COPY dataset dataset
COPY training training
COPY examples examples
RUN pip install --no-deps . && rm -rf build *.egg-info && agentvln --version

# Every process joins the router service of docker-compose.yml unless told otherwise.
ENV AGENTVLN_ZENOH_CONNECT=tcp/router:7447
USER agentvln
EXPOSE 8080 7447
ENTRYPOINT ["agentvln"]
CMD ["--help"]
