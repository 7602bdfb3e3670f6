"""The pure numerical core of capnav: magnetics, localization, actuation, propulsion, paths and
trajectory following. numpy/scipy/casadi/scikit-learn only; no I/O, no asyncio, no drivers."""
