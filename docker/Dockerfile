# syntax=docker/dockerfile:1
#
# One image for both processes of uwb-ibe: the offboard server and the vehicle.
# The entrypoint is the `uwb-ibe` console script, so the container's command is a CLI line:
#
#   docker build -f docker/Dockerfile -t uwb-ibe .            (from the repository root)
#   docker run --rm uwb-ibe offboard serve --bind tcp://0.0.0.0:5555
#   docker run --rm -v "$PWD/out:/out" uwb-ibe onboard fly --framework base --out /out/base
#
# The two-service demo is docker/compose.yaml; docker/README.md explains it, and why the
# torch wheel this pulls by default is the large CUDA build (and how to pick the CPU one).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# The services run as this unprivileged user; /out is where a vehicle writes its metrics.
RUN useradd --create-home --uid 1000 --user-group --shell /usr/sbin/nologin uwb \
 && mkdir /out \
 && chown uwb:uwb /out

WORKDIR /src

# The dependencies first, in a layer of their own: torch is large, and this layer is rebuilt only
# when pyproject.toml or constraints.txt change, not on every edit of the sources.
COPY pyproject.toml constraints.txt ./
# An additional package index for pip, unset by default (everything then comes from PyPI).
# docker/README.md: setting it to PyTorch's CPU-only wheel index gives the small CPU torch.
ARG PIP_EXTRA_INDEX_URL
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" > /tmp/requirements.txt \
 && pip install -c constraints.txt -r /tmp/requirements.txt \
 && rm /tmp/requirements.txt

# Then the package itself (a regular, non-editable install; no test extras).
COPY README.md ./
COPY protocol/ protocol/
COPY sim/ sim/
COPY onboard/ onboard/
COPY offboard/ offboard/
COPY uwb_ibe/ uwb_ibe/
RUN pip install -c constraints.txt . \
 && rm -rf build ./*.egg-info \
 && uwb-ibe --version

# The compiled kernels (numba), built once here into a cache the service user owns (site-packages
# is root's): one lap each of base and the oracle (without and with a bias profile), the SBE and
# base on A-real (the realistic error models, and the periods flown in Python while the barometer
# is zeroed) compiles the closed loop's, the offboard warm-up the lap update's, so no container
# compiles at its first flight or lap. They run outside /src, whose uwb_ibe/ folder would shadow
# the installed package (its uwb_ibe.protocol, uwb_ibe.sim, ... are the folders beside it there).
ENV NUMBA_CACHE_DIR=/var/cache/uwb-ibe/numba
RUN mkdir -p "$NUMBA_CACHE_DIR" \
 && cd / \
 && python -c "from uwb_ibe.sim.scenario import load_scenario; from uwb_ibe.flight import fly; [fly(load_scenario(s), f, 1, 0) for s, f in (('A', 'base'), ('A', 'oracle'), ('A', 'sbe'), ('A-real', 'base'))]" \
 && python -c "from uwb_ibe.offboard.frameworks import warm_up; warm_up()" \
 && chown -R uwb:uwb /var/cache/uwb-ibe

USER uwb
WORKDIR /home/uwb

# The offboard server's ZeroMQ ROUTER port (docker/compose.yaml binds tcp://0.0.0.0:5555).
EXPOSE 5555

ENTRYPOINT ["uwb-ibe"]
CMD ["--help"]
