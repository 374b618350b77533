"""Every file gtsam-mig reads or writes beyond a sensor model's own: observation documents and
projector logs, tie points, GCPs, control points, ISIS control networks, GeoTIFF images, adjusted RPCs, batch results,
the CSV/GeoJSON reports, and the datasets shipped in the package."""
