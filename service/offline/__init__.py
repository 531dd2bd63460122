"""The offline runs' shared parts: scan selection and the initial pose, the pipeline that `localize`, `eval`,
bench P2 and `bench-global` run (the service's tracker over a dataset's scans, with observers), and their scores."""
