"""Metrics: ADD(-S) and the instance evaluation loop, 3D IoU (exact and legacy), NOCS mAP,
tracking metrics."""
