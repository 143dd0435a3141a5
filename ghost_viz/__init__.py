"""GHOST-Viz: the viser app (``ghost-viz``) that shows every GHOST layer and compares depth in 3D.

Layout: ``app`` (server and CLI), ``tab`` (one browser tab's handlers), ``panels`` (its GUI handles),
``state`` (its records), ``engine`` (one run: pipeline, depth, metrics, with reuse), ``worker`` (the one
model queue), ``inputs`` (upload decoding with caps), ``scene`` (point clouds and frustums),
``rerun_log`` (the per-tab .rrd), ``export`` (figure, PLY/GLB, NPZ).
"""
