"""The transport: wire codecs, the Zenoh session, the server and its tracker processes, its trajectory logs and
checkpoints (journal), the cluster of instances, the client, replay."""
