# Reproducible idem_yade: Debian 12 (bookworm), YADE 2023.02a and every dependency from
# Debian, installed by the same script and package list as on a bare machine.
#
#   docker build -f docker/Dockerfile -t idem_yade .
#   docker run --rm -v "$PWD/out:/work/out" idem_yade            # three-particle run
#   docker run --rm -w /opt/idem_yade idem_yade bash tools/run_tests.sh   # the test suite (from the repo copy)
FROM debian:bookworm-slim

ENV DEBIAN_FRONTEND=noninteractive \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLBACKEND=Agg \
    OMP_NUM_THREADS=1

WORKDIR /opt/idem_yade
# the package list and the installer first, so the layer with YADE is cached
COPY debian-packages.txt ./
COPY tools/setup.sh tools/setup.sh
RUN bash tools/setup.sh && rm -rf /var/lib/apt/lists/*

COPY . .
# the repo installed for Debian's python3 (the interpreter YADE runs) by the same script as
# on a bare machine: editable, from /opt/idem_yade, without pip fetching anything (every
# dependency is already there from Debian)
RUN bash tools/setup.sh \
    && cd / && python3 -c "import idem_yade; print('idem_yade', idem_yade.__version__)" && idem-yade --help >/dev/null

WORKDIR /work
CMD ["bash", "/opt/idem_yade/tools/run_main.sh", "--out", "/work/out/three_particle"]
