"""The Equi-GSPR network (torch): graph, descriptor, equivariant layers, LRFT,
similarity check, pose decoder, losses and quaternion maths."""

from .config import NetworkConfig
from .decoder import PoseDecoder
from .descriptor import PointDescriptor, PointNetDescriptor, SuppliedDescriptor, edge_invariants, point_invariants
from .egnn_layer import EquivariantGraphLayer, masked_softmax
from .equigspr import (
    EncoderOutput,
    EquiGSPR,
    EquiGSPREncoder,
    NetworkOutput,
    OnnxEncoderWrapper,
    OnnxHeadWrapper,
    OnnxWrapper,
    count_parameters,
)
from .frames import cross, edge_frames, neighbourhood_centre, smooth_normalize
from .graph import GraphBuilder, ball_query, build_graph, gather_neighbours, knn_graph, masked_mean, mean_weights
from .losses import registration_loss, rotation_loss, translation_loss
from .lrft import LowRankFeatureTransform
from .rotations import (
    canonical_quaternion,
    matrix_to_quaternion,
    normalize_quaternion,
    quaternion_conjugate,
    quaternion_geodesic,
    quaternion_multiply,
    quaternion_to_matrix,
)
from .similarity import (
    SimilarityMatcher,
    SimilarityOutput,
    rank_regulariser,
    row_softmax,
    similarity_matrix,
    submatrix_check,
    window_determinants,
)

__all__ = [
    "NetworkConfig",
    "EquiGSPR",
    "EquiGSPREncoder",
    "EncoderOutput",
    "NetworkOutput",
    "OnnxWrapper",
    "OnnxEncoderWrapper",
    "OnnxHeadWrapper",
    "count_parameters",
    "PointDescriptor",
    "PointNetDescriptor",
    "SuppliedDescriptor",
    "point_invariants",
    "edge_invariants",
    "EquivariantGraphLayer",
    "masked_softmax",
    "LowRankFeatureTransform",
    "SimilarityMatcher",
    "SimilarityOutput",
    "similarity_matrix",
    "row_softmax",
    "rank_regulariser",
    "window_determinants",
    "submatrix_check",
    "PoseDecoder",
    "GraphBuilder",
    "knn_graph",
    "ball_query",
    "build_graph",
    "gather_neighbours",
    "masked_mean",
    "mean_weights",
    "cross",
    "edge_frames",
    "neighbourhood_centre",
    "smooth_normalize",
    "registration_loss",
    "rotation_loss",
    "translation_loss",
    "normalize_quaternion",
    "canonical_quaternion",
    "quaternion_conjugate",
    "quaternion_multiply",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "quaternion_geodesic",
]
