# fieldloc under Docker Compose (README "Docker"). From the repository root:
#   docker compose -f docker/compose.yaml up --exit-code-from robot
#       a Zenoh router, the localisation service and a robot replaying the 100 odd KITTI keyframes to it
#   docker compose -f docker/compose.yaml --profile batch up --exit-code-from eval eval
#       `fieldloc eval` of configs/eval/kitti00-shared.yaml on a Dask scheduler with two workers
# Zenoh uses explicit tcp endpoints between the containers (no multicast scouting in Docker networks).
# Host environment: FIELDLOC_DATA (absolute path of the data folder, default ../../shared/data from this file),
# mounted read-only at /data; FIELDLOC_RESULTS (absolute path; default the named volume `results`) at /results.
name: fieldloc

x-fieldloc: &fieldloc
  image: fieldloc
  build: {context: .., dockerfile: docker/Dockerfile}
  init: true              # replay and the Dask processes do not handle SIGTERM as PID 1
  environment:
    FIELDLOC_DATA: /data
  volumes:
    - ${FIELDLOC_DATA:-../../shared/data}:/data:ro
    - ${FIELDLOC_RESULTS:-results}:/results
    - maps:/maps                                # the service's map and its field cache
    - cache:/home/fieldloc/.cache/fieldloc      # FIELDLOC_CACHE: maps that eval builds from datasets

services:
  router:
    <<: *fieldloc
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["127.0.0.1:${FIELDLOC_ZENOH_PORT:-7447}:7447"]     # robots outside Docker: --connect tcp/127.0.0.1:7447

  service:
    <<: *fieldloc
    depends_on: [router]
    # build the map from the even scans on the first start (kept in the maps volume), then serve it
    entrypoint: ["sh", "-c"]
    command:
      - >-
        { test -f /maps/kitti00.pcd ||
        fieldloc map build /data/kitti00-keyframes --every 2 --offset 0 -o /maps/kitti00.pcd; } &&
        exec fieldloc serve --map /maps/kitti00.pcd --mode client --zenoh-config docker/zenoh-client.json5
        --connect tcp/router:7447

  robot:
    <<: *fieldloc
    depends_on: [service]
    # waits (--wait) while the service builds its map and field; 2 Hz leaves the service slack on a small
    # machine (a dropped keyframe doubles the gap to track); the summary goes to /results/replay-r1.json
    command: ["replay", "/data/kitti00-keyframes", "--zenoh-config", "docker/zenoh-client.json5",
              "--connect", "tcp/router:7447", "--robot", "r1", "--offset", "1", "--every", "2", "--rate", "2",
              "--wait", "600", "--json", "/results/replay-r1.json"]

  # --profile batch: fieldloc eval on a Dask cluster; the workers see the same /data, /results and cache paths
  dask-scheduler:
    <<: *fieldloc
    profiles: [batch]
    entrypoint: ["dask"]
    command: ["scheduler", "--port", "8786", "--dashboard-address", ":8787"]
    ports: ["127.0.0.1:${FIELDLOC_DASK_DASHBOARD:-8787}:8787"]

  dask-worker-1: &worker
    <<: *fieldloc
    profiles: [batch]
    depends_on: [dask-scheduler]
    entrypoint: ["dask"]
    command: ["worker", "tcp://dask-scheduler:8786", "--nworkers", "1", "--nthreads", "1", "--name", "worker-1"]

  dask-worker-2:
    <<: *worker
    command: ["worker", "tcp://dask-scheduler:8786", "--nworkers", "1", "--nthreads", "1", "--name", "worker-2"]

  eval:
    <<: *fieldloc
    profiles: [batch]
    depends_on: [dask-scheduler, dask-worker-1, dask-worker-2]
    command: ["eval", "configs/eval/kitti00-shared.yaml", "--scheduler", "tcp://dask-scheduler:8786",
              "--out", "/results/kitti00"]

volumes:
  results:
  maps:
  cache:
