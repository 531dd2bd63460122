# fieldloc eval example: the shared KITTI keyframes with the standard protocol (map from the even scans,
# localise the odd scans from the first odd scan's ground truth), the default config. Paths resolve against this
# file's folder; ${FIELDLOC_DATA} (default ../shared/data from the current folder) is expanded.
#   fieldloc eval configs/eval/kitti00-shared.yaml --out eval-results/kitti00
runs:
  - name: kitti00-default
    dataset: ${FIELDLOC_DATA}/kitti00-keyframes
    map: {every: 2, offset: 0}        # or {file: path/to/map.pcd}
    localize: {every: 2, offset: 1}
    config: {}                        # overrides of configs/default.yaml, e.g. {matcher: {query_voxel: 0.8}}
    # initial_pose: "x y z roll pitch yaw"   # m, deg; default: the first localised scan's ground truth
