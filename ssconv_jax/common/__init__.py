"""Plumbing shared by every layer (standard library and numpy only): typed config dataclasses
from plain dicts (``config``), the one JSON writing policy (``jsonio``), the lock that keeps
one process at a time in a run folder (``filelock``) and several calls of a predictor in flight
at once (``inflight``)."""
