# dualpilot: the dual-model openpilot runtime on a PC. `docker run --rm dualpilot` runs the demo.
# CAN goes over a python-can bus in a private network namespace when the container may create one
# (docker run --cap-add NET_ADMIN, or --privileged); else camerad delivers the logged CAN itself.
FROM python:3.11-slim

# gcc and libc6-dev: pandad compiles the panda's safety code (opendbc's C sources) on first use
RUN apt-get update && apt-get install -y --no-install-recommends iproute2 gcc libc6-dev && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/dualpilot
COPY pyproject.toml README.md ./
COPY common common
COPY msgs msgs
COPY runtime runtime
COPY car car
COPY tools tools
RUN pip install --no-cache-dir .

ENV DUALPILOT_CACHE=/var/cache/dualpilot
WORKDIR /work
CMD ["dualpilot", "demo", "--out", "/work/dualpilot-demo"]
