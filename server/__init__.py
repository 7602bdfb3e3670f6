"""The capnav service and its command line."""
