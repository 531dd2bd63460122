"""The view (the `view` extra, rerun-sdk): Rerun recordings of the map and the robots, live from a service or offline."""
