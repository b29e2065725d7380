"""The flowdet network: one module per part (see :mod:`flowdet.model.flowdet` for the data flow).

The BEV canvas comes from the pillar feature net (:mod:`flowdet.model.pillars`) or, with
``model.backbone="second"``, from SECOND's 3D part (:mod:`flowdet.model.second`, on the pure-torch
sparse convolutions of :mod:`flowdet.model.sparse` and the voxelisation of :mod:`flowdet.model.voxel`).
"""
from flowdet.model.center_head import Detections
from flowdet.model.flowdet import FlowDet, FlowDetOutput
from flowdet.model.second import SECONDEncoder
from flowdet.model.sparse import SparseConv3d, SparseTensor, SubMConv3d

__all__ = ["Detections", "FlowDet", "FlowDetOutput", "SECONDEncoder", "SparseConv3d", "SparseTensor", "SubMConv3d"]
