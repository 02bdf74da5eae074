"""A compact depth-supervised NeRF (instant-ngp's hash grid, in PyTorch) on the synthetic rooms.

``run_nerf`` (the ``depth-recipes nerf`` command) trains one NeRF per depth source (``none``,
``gt``, or depth-model run folders) on a few posed views of a room and tests each on held-out
views; see docs/nerf.md.
"""

from .encoding import HashEncoding, spherical_harmonics
from .experiment import run_nerf
from .field import RadianceField
from .field_training import NerfSettings, evaluate_field, render_views, scene_rays, train_field
from .rays import box_bounds, camera_rays, importance_samples, stratified_samples
from .render import composite, render_rays, render_weights
from .summary import load_results, paired_difference
from .supervision import DepthSource, depth_targets, parse_depth_sources, true_distance
from .views import SceneViews, load_views, parse_scene

__all__ = ["HashEncoding", "spherical_harmonics", "RadianceField", "camera_rays", "box_bounds", "stratified_samples",
           "importance_samples", "render_weights", "composite", "render_rays", "DepthSource", "parse_depth_sources",
           "depth_targets", "true_distance", "NerfSettings", "scene_rays", "train_field", "render_views",
           "evaluate_field", "run_nerf", "SceneViews", "load_views", "parse_scene", "load_results", "paired_difference"]
