"""Sub-commands of ``capnav``; each module has ``register(subparsers)`` and a ``run(args)``."""
