"""Plumbing shared by every layer (standard library and numpy only): typed config dataclasses
from plain dicts (``config``), the one JSON writing policy (``jsonio``) and the lock that keeps
one process at a time in a run folder (``filelock``)."""
