"""capnav daemon: station, loops, workflow, safety, API, storage, recording."""
