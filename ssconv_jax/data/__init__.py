"""Synthetic RGB-D objects in the real on-disk formats, dataset readers and batching."""
