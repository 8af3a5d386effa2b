"""A scan ready to render: loaded (with its sidecar), cleaned and put in the canonical frame, the
same way by `dataprep view`, a render worker and the benchmarks."""
from __future__ import annotations

from pathlib import Path

from dataprep.inputs.canonical import canonicalise
from dataprep.inputs.clean import clean_scan
from dataprep.inputs.scan import Scan
from dataprep.inputs.scans import ScanSource, load_scan, source_for_path


def prepare_scan(scan: Path | str | ScanSource, max_faces: int | None = None,
                 target_height: float | None = None) -> Scan:
    """``scan``: a scan folder, a mesh file or a discovered ScanSource. ``max_faces``: decimate to
    this budget (None: keep every face); ``target_height``: metres (None: the scan's own)."""
    source = scan if isinstance(scan, ScanSource) else source_for_path(Path(scan))
    return canonicalise(clean_scan(load_scan(source), max_faces=max_faces), **source.frame,
                        target_height=target_height)
