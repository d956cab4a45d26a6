# One image for every canflock node: zenoh-router, bus broker, supervisor, leader, motors,
# bridge and recorder are all `canflock <subcommand>` (see docker/compose.yaml).
#
#   podman build -f docker/Dockerfile -t localhost/canflock .          (from the repository root)
#   podman build --build-arg BASE=localhost/canflock-base:bookworm ...  (no registry: ci-rig.sh)
#
# BASE needs python3 (>= 3.11, the project's requires-python) with venv and pip; the default is
# the official slim image, docker/ci-rig.sh builds a Debian bookworm one (python 3.11) locally.
ARG BASE=python:3.12-slim
FROM ${BASE}

ENV VIRTUAL_ENV=/opt/canflock \
    PATH=/opt/canflock/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    CANFLOCK_RUN_DIR=/run/canflock

WORKDIR /src
# the dependencies first (their own layer: a change of the code does not download them again),
# the extras too (canflock[all]): the image runs every node
COPY pyproject.toml README.md LICENSE ./
RUN python3 -m venv /opt/canflock \
    && python3 -c "import tomllib; d = tomllib.load(open('pyproject.toml', 'rb')); \
x = d['project']['optional-dependencies']; \
print('\n'.join([*d['build-system']['requires'], *d['project']['dependencies'], \
*x['zenoh'], *x['rerun'], *x['plot']]))" \
        > /tmp/requirements.txt \
    && pip install --progress-bar off -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt
COPY protocol/ protocol/
COPY control/ control/
COPY sim_bus/ sim_bus/
COPY rig/ rig/
COPY recording/ recording/
COPY nodes/ nodes/
COPY studies/ studies/
COPY host/ host/
COPY cli/ cli/
COPY api/ api/
COPY entry/ entry/
RUN pip install --progress-bar off --no-deps --no-build-isolation . \
    && rm -rf /src/build /src/*.egg-info \
    && rerun analytics disable \
    && canflock --help > /dev/null \
    && mkdir -p /run/canflock /data

WORKDIR /data
# exec form: the node itself gets SIGTERM (every canflock node stops cleanly on it); compose
# adds an init process (init: true) so that a signal never meets a PID 1 without a handler
ENTRYPOINT ["canflock"]
CMD ["--help"]
