# The image test's eval (.ci/image): a quick run on the shared KITTI keyframes. The map is built from every 4th
# scan (cached in FIELDLOC_CACHE); the last 30 odd scans (141, 143, ..., 199) are tracked from scan 141's ground
# truth. About 15 s on 2 cores.
#   fieldloc eval docker/smoke-eval.yaml --out /results/smoke      (in the image: /work, FIELDLOC_DATA=/data)
runs:
  - name: kitti00-smoke
    dataset: ${FIELDLOC_DATA}/kitti00-keyframes
    map: {every: 4, offset: 0}
    localize: {every: 2, offset: 141}
