"""jaxgrasp.kernels: the pure point-cloud and geometry ops.

Installed as ``jaxgrasp.kernels`` from the repository's top-level ``kernels/``
folder. Every function is pure, jit- and vmap-compatible, with static
capacities and masks for variable sizes; shapes and frames are in each
docstring. This package imports only jax and numpy: never models, data or
training code, so other JAX projects can reuse it alone.

One concept per module:

  transforms  rigid transforms of points, pose inversion
  sampling    farthest_point_sample
  grouping    ball_query, cylinder_query, multi_scale_cylinder_query, knn
  eigh        eigh3 (batched symmetric 3x3 eigendecomposition)
  geometry    masked_covariance, local_geometry, multi_scale_geometry (MSGeoGrasp eq. 4-10)
  heatmap     HGGD: gaussian_heatmap, decode_heatmap, greedy_center_nms, grid_attributes, decode_grid
  anchors     HGGD: shift_anchors (non-uniform anchor shifting), uniform_anchors
  nms         grasp_nms (the GraspNet protocol's greedy NMS)
  collision   gripper_collision (model-free collision and emptiness, protocol gripper)
  voxel       voxelize, kernel_map, downsample, upsample_map (sparse 3-D conv maps)
  contacts    jaw_contacts, force_closure_mu, contact_angles (dense grasp labels, evaluation)
  mesh        closest_point_on_triangles, winding_number, signed_distance, ray_mesh_intersect, tile_order,
              prepare_ray_mesh / ray_mesh_intersect_prepared / _batched (a mesh prepared once, cast many times)
"""

from .anchors import AnchorShift, shift_anchors, uniform_anchors
from .collision import GripperCollision, collision_of_grasps, gripper_collision
from .eigh import Eigh3Result, eigh3
from .geometry import LocalGeometry, local_geometry, masked_covariance, multi_scale_geometry
from .grouping import Grouped, Knn, ball_query, cylinder_query, knn, multi_scale_cylinder_query
from .heatmap import (
    GridAttributes,
    GridGrasps,
    HeatmapPeaks,
    decode_grid,
    decode_heatmap,
    gaussian_heatmap,
    greedy_center_nms,
    grid_attributes,
)
from .contacts import DEFAULT_MU_BINS, ForceClosure, JawContacts, contact_angles, force_closure_mu, jaw_contacts
from .mesh import (ClosestPoint, RayHit, RayMesh, closest_point_on_triangles, mesh_triangles, prepare_ray_mesh,
                   ray_mesh_intersect, ray_mesh_intersect_batched, ray_mesh_intersect_prepared, signed_distance,
                   stack_ray_meshes, tile_order, winding_number)
from .nms import grasp_nms, nms_of_grasps
from .sampling import farthest_point_sample
from .transforms import invert_pose, transform_points
from .voxel import Voxels, child_offsets, downsample, kernel_map, kernel_offsets, upsample_map, voxelize

__all__ = [
    "DEFAULT_MU_BINS", "ForceClosure", "JawContacts", "contact_angles", "force_closure_mu", "jaw_contacts",
    "AnchorShift", "Eigh3Result", "GridAttributes", "GridGrasps", "GripperCollision", "Grouped",
    "HeatmapPeaks", "Knn", "LocalGeometry", "Voxels",
    "ball_query", "child_offsets", "collision_of_grasps", "cylinder_query", "decode_grid",
    "decode_heatmap", "downsample", "eigh3", "farthest_point_sample", "gaussian_heatmap",
    "grasp_nms", "greedy_center_nms", "gripper_collision", "grid_attributes", "invert_pose", "kernel_map",
    "kernel_offsets", "knn", "local_geometry", "masked_covariance", "multi_scale_cylinder_query",
    "multi_scale_geometry", "nms_of_grasps", "shift_anchors", "transform_points", "uniform_anchors",
    "upsample_map", "voxelize",
    "ClosestPoint", "RayHit", "RayMesh", "closest_point_on_triangles", "mesh_triangles", "prepare_ray_mesh",
    "ray_mesh_intersect", "ray_mesh_intersect_batched", "ray_mesh_intersect_prepared", "stack_ray_meshes",
    "tile_order", "signed_distance", "winding_number",
]
