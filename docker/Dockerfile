# fieldloc: one image for the service, the robot replayer, `fieldloc eval` and its Dask scheduler and workers.
#   docker build -f docker/Dockerfile -t fieldloc .          (from the repository root; see README "Docker")
FROM docker.io/library/debian:bookworm-slim

# Python (bookworm's system Python refuses pip: PEP 668, so a venv) and the system libraries open3d-cpu loads.
# open3d links libGL/libEGL/libGLX, but fieldloc never opens a GL context: the small glvnd libraries of libgl1,
# libegl1 and libglx0 are unpacked without their hard dependency on Mesa's drivers (LLVM, ~200 MB).
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv libusb-1.0-0 libgomp1 libx11-6 libglvnd0 \
 && cd /tmp && apt-get download libgl1 libegl1 libglx0 2> /dev/null \
 && for deb in ./*.deb; do dpkg-deb -x "$deb" /; done && rm ./*.deb && ldconfig \
 && apt-get clean && rm -rf /var/lib/apt/lists/*

RUN python3 -m venv /opt/fieldloc
ENV PATH=/opt/fieldloc/bin:$PATH \
    PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONUNBUFFERED=1 \
    FIELDLOC_DATA=/data

# The dependencies first, in their own layer, so a change of the sources alone does not download them again.
# /run/host-ca.crt exists only when the build mounts it (a proxy's CA, see .ci/image); elsewhere the `if` is a no-op.
COPY pyproject.toml /src/
RUN if [ -f /run/host-ca.crt ]; then export PIP_CERT=/run/host-ca.crt; fi \
 && python3 -c "import tomllib; print('\n'.join(tomllib.load(open('/src/pyproject.toml', 'rb'))['project']['dependencies']))" > /tmp/deps.txt \
 && pip install -r /tmp/deps.txt \
 && rm /tmp/deps.txt \
 && find /opt/fieldloc/lib -type d -name tests -prune -exec rm -rf {} +   # the wheels' own test suites, ~140 MB

# The package itself (not editable); the configs stay in /work as in a checkout (configs/eval/*.yaml)
COPY README.md /src/
COPY matching /src/matching
COPY landmarks /src/landmarks
COPY service /src/service
COPY configs /src/configs
RUN if [ -f /run/host-ca.crt ]; then export PIP_CERT=/run/host-ca.crt; fi \
 && pip install /src \
 && mkdir -p /work/docker && cp -r /src/configs /work/ && rm -rf /src \
 && python -c "import open3d, fieldloc.service.server, fieldloc.service.evaluation.evaluate, distributed" && fieldloc --version

# numba's compiled kernels, built once here (about half a minute) instead of in every new container: a warm-up over
# a small synthetic map compiles what the service, localize and eval run, into a cache every user may read.
ENV NUMBA_CACHE_DIR=/opt/fieldloc/numba-cache
RUN python -c "from fieldloc.service.config import Config; from fieldloc.matching.field import LikelihoodField; \
from fieldloc.matching.maps import merge_scans; from fieldloc.service.datasets.synthetic import simulate_dataset; \
from fieldloc.matching.ground import GroundMap; \
from fieldloc.service.transport.track import warm_up, warm_up_scan; c = Config(); s, p = simulate_dataset(4, seed=0); \
m = merge_scans(zip(s, p), c.map.voxel, c.preprocess.min_range, c.preprocess.max_range); \
print('numba kernels compiled in %.0f s' % warm_up(LikelihoodField.build(m, c.field), c, *warm_up_scan(m, c), \
GroundMap.from_points(m, c.ground)))" \
 && chmod -R a+rwX /opt/fieldloc/numba-cache

# the image test's eval spec and the Zenoh client config of docker/compose.yaml
COPY docker/smoke-eval.yaml docker/zenoh-client.json5 /work/docker/

# Non-root; data is mounted read-only at /data, results and caches go to writable volumes
RUN useradd --create-home --uid 1000 fieldloc \
 && mkdir -p /results /maps /home/fieldloc/.cache/fieldloc \
 && chown -R fieldloc:fieldloc /work /results /maps /home/fieldloc/.cache
USER fieldloc
WORKDIR /work
EXPOSE 7447 8786
ENTRYPOINT ["fieldloc"]
CMD ["--help"]
