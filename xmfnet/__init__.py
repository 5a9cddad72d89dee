"""XMFnet: image-guided point cloud completion (Aiello et al., NeurIPS 2022) in pure PyTorch.

Modules: ``ops`` (kNN, Chamfer, FPS), ``nn`` (the network; its encoders
``point_encoder`` and ``image_encoder``), ``config`` (dataclasses, presets and
recipes; each knob's default and help), ``modes`` (the training modes), ``checkpoints`` (the
authors' checkpoints in and out), ``losses``, ``render`` (soft-silhouette point renderer),
``objectives`` (the step losses), ``train`` (the loop), ``train_state`` (its checkpoints and
resume), ``validation``, ``run`` (a run's description and its one builder), ``options`` (command-line
options from config fields), ``clouds`` (cloud files in and out), ``capture`` (completion inputs),
``evaluate`` / ``metrics`` (the ShapeNet-ViPC protocol), ``inference``. See docs/XMFNET.md.
"""

from .config import PRESETS, RECIPES, Recipe, TrainConfig, XMFnetConfig, get_config
from .evaluate import EvalReport, evaluate_model
from .image_encoder import load_resnet18_weights
from .inference import complete, load_model
from .losses import chamfer_l1, density_aware_chamfer, rendering_loss, silhouette_edge_band, weighted_chamfer
from .metrics import completion_metrics
from .nn import XMFnet
from .ops import chamfer_distance, knn_points, nearest_neighbours, sample_farthest_points
from .render import project_points, render_silhouette
from .run import DataSpec, LoopSpec, ModelSpec, RecipeSpec, RunSpec, build, run_training
from .train import Trainer

__all__ = [
    "PRESETS", "RECIPES", "Recipe", "TrainConfig", "XMFnetConfig", "get_config",
    "EvalReport", "evaluate_model", "complete", "load_model",
    "chamfer_l1", "density_aware_chamfer", "rendering_loss", "silhouette_edge_band", "weighted_chamfer",
    "completion_metrics", "XMFnet", "load_resnet18_weights",
    "chamfer_distance", "knn_points", "nearest_neighbours", "sample_farthest_points",
    "project_points", "render_silhouette", "Trainer",
    "DataSpec", "LoopSpec", "ModelSpec", "RecipeSpec", "RunSpec", "build", "run_training",
]
