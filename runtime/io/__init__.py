"""Mocap file I/O (BVH, Bandai and rig-map retargets, motion .npz); apps need not ship it."""
