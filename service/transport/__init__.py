"""The transport: wire codecs, the Zenoh session, the server and its tracker processes, the client, replay."""
