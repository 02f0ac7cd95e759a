"""Plumbing shared by every layer (standard library and numpy only): typed config dataclasses
from plain dicts (``config``), the one JSON writing policy (``jsonio``), the lock that keeps
one process at a time in a run folder (``filelock``), several calls of a predictor in flight
at once (``inflight``) and the process's host-memory policy (``host_memory``: huge pages for
XLA:CPU's large buffers, or keep them mapped for its next call)."""
