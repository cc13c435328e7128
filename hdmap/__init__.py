"""hdmap: panorama HD maps from one front camera (FTVP BEV prediction, log-odds fusion, GIS exports)."""

from hdmap.threads import prefer_passive_wait

# Before anything imports torch: libgomp reads OMP_WAIT_POLICY once, when it is loaded,
# and its default (spinning) workers collapse inference on a busy machine (hdmap.threads).
prefer_passive_wait()
