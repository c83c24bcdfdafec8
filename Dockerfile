# The ddfsim image: world and agent services of docker-compose.yml (the router service uses
# the eclipse/zenoh image instead). Build: docker build -t ddfsim:latest .
FROM python:3.11-slim

# gtsam, shapely and numba ship manylinux wheels; nothing to compile at install.
ENV PIP_NO_CACHE_DIR=1 \
    PYTHONUNBUFFERED=1 \
    OPENBLAS_NUM_THREADS=1 \
    OMP_NUM_THREADS=1 \
    NUMBA_CPU_NAME=generic

WORKDIR /app
# Dependencies first (pinned in pyproject.toml, eclipse-zenoh among them), so editing the
# code does not reinstall them.
COPY pyproject.toml README.md ./
COPY common/__init__.py common/
COPY ddfsim/__init__.py ddfsim/
COPY robot_agent/__init__.py robot_agent/
COPY world_server/__init__.py world_server/
RUN pip install -e .
COPY common common
COPY ddfsim ddfsim
COPY robot_agent robot_agent
COPY world_server world_server
COPY launch_configs launch_configs
# Editable install on purpose: the code finds launch_configs/ (configs and the zenoh
# client config) next to its own source, i.e. in /app, where compose also mounts it.
RUN pip install --no-deps -e .
# numba's machine code for the agents' kernels and the world's scorer, compiled once into
# the image (about 20 s) instead of by every container at its start
# (robot_agent/kernels.py, world_server/scoring_kernels.py); for a generic x86-64 CPU
# (NUMBA_CPU_NAME above), so the cache holds on any host the image runs on.
RUN python -c "from robot_agent import kernels; from world_server import scoring_kernels; \
    kernels.warm_up(); scoring_kernels.warm_up()"

CMD ["ddfsim", "--help"]
