"""The trajectory GT database (``flowgt build-gtdb``) and sequence GT sampling.

* :func:`build_gtdb` - ``OUT/gtdb/`` from a finished build: an index in Parquet (one row per
  sample x instance) and the points of every entry's whole trajectory in Zarr, in the entry's
  keyframe box frame (:mod:`nusc_flowgt.gtdb.entries` gives the frames and formulas).
* :class:`GTDatabase` - random access to entries (memory-mapped); :func:`validate_gtdb`.
* :class:`SequenceGTSampler` - pastes entries into a :class:`~nusc_flowgt.sample.Sample` with
  collision checks over the whole trajectory and consistent motion labels.

Example::

    from nusc_flowgt.gtdb import GTDatabase, SequenceGTSampler
    db = GTDatabase(OUT)
    sampler = SequenceGTSampler(db, class_counts={"bus": 4}, min_points=5, nsweeps=10)
    augmented = sampler(BuildReader(OUT).read(token), np.random.default_rng(0))
"""
from nusc_flowgt.gtdb.boxes import bev_overlap, box_to_transform, points_in_box, transform_to_box
from nusc_flowgt.gtdb.build import build_gtdb
from nusc_flowgt.gtdb.entries import EntryBatch, extract_entries
from nusc_flowgt.gtdb.sampler import SequenceGTSampler, first_collisions
from nusc_flowgt.gtdb.reader import GTDatabase, read_gtdb_manifest
from nusc_flowgt.gtdb.validate import validate_gtdb

__all__ = [
    "EntryBatch", "GTDatabase", "SequenceGTSampler", "bev_overlap", "box_to_transform", "build_gtdb",
    "extract_entries", "first_collisions", "points_in_box", "read_gtdb_manifest", "transform_to_box",
    "validate_gtdb",
]
