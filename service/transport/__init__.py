"""The transport: wire codecs, the Zenoh session, the server and its tracker processes, the cluster of
instances, the client, replay."""
