"""Plumbing shared by every layer (standard library and numpy only): typed config dataclasses
from plain dicts (``config``) and the one JSON writing policy (``jsonio``)."""
