"""Demo presets as typed functions (the flax ``configs/`` style): each returns a
:class:`~ssconv_jax.pipelines.driver.DemoConfig` = the run config plus the synthetic data to
generate for it (:class:`BopDemoData` or :class:`NocsDemoData`).

=================  ==============================================================================
``instance_cpu``   <= 15 min on 2 cores: 4 objects (a symmetric can, camera, duck, stapler),
                   LineMOD-like views (camera above the object, in-plane rotation +-30 deg, as on
                   a table), 256-point clouds on a 32^3 grid of 1 cm voxels, the MLP head (it
                   exploits the view prior and learns fastest in this budget: measured 48.8 %
                   mean ADD(-S) with the equivariant head against 73-78 % with the MLP; see the
                   README), two stages with Feature-Steering refining the two finest levels;
                   1400 steps of batch 16 halving the rate every 400 (the budget the 15 min allow
                   on a quiet machine) with sensor noise on the training clouds (the defaults
                   of :class:`~ssconv_jax.pipelines.sensor_noise.SensorNoise`): measured on the
                   same data and seeds, 73.1 % (1000 steps, no noise) -> 76.2 % (noise) ->
                   80.0 % (noise, 1300 steps halving every 400) -> 85.6 % (this preset, the
                   gather_scatter dataflow). At test time the pose is the consensus of the
                   network on 5 turned views of each cloud
                   (:class:`~ssconv_jax.pipelines.pose_views.ViewConsensus`: the MLP head is
                   not equivariant, and its answers scatter where it is unsure), then refined
                   by ICP against the object model
                   (:class:`~ssconv_jax.pipelines.pose_refine.IcpRefine`); the demo prints
                   the network's one-pass accuracy beside it. README for the fresh-clone runs.
``instance_gpu``   all 12 objects over the full view sphere, the paper's clouds (1024 points,
                   64^3 grid of 5 mm voxels), the equivariant head, all levels steered, 30k steps.
``category_cpu``   <= 15 min on 2 cores (data included): NOCS-style scenes, 256-point clouds on a
                   32^3 grid of 1.5 cm voxels (laptops reach 40 cm), the MLP head, Plain12, the
                   two finest levels refined by Feature-Steering; 24 training shapes per class
                   (the test scenes use 3 others): with the generator's default 6 the network
                   learnt its training shapes (92.7 % within 10 deg 5 cm on held-out
                   training-scene frames) far better than unseen ones. The MLP head: the
                   equivariant one reached 5deg5cm 4.6 / 10deg5cm 19.0 mAP against 27.0 / 42.1.
``category_gpu``   the original's REAL275 setup (``REAL275/config.yaml``, ``model.py``): 1024-point
                   clouds on a 64^3 grid of 15 mm voxels (0.96 m), Plain24, the MLP heads, all
                   levels steered, its losses (rotation: mean of the per-column L2 distances;
                   translation, size in metres; NOCS L2; weights 1; no vote term) and no
                   augmentation; Adam lr 0.01 (b1 0.5), batch 64, halved every 10000 steps
                   (StepLR every 2 epochs of 5000 batches), 100000 steps (20 epochs). Trained on
                   the synthetic scenes of the demo; for REAL275 set ``dataset`` and
                   ``train_subsets`` (e.g. [[camera/train, 3], [real/train, 1]]).
``tracking_cpu``   <= 15 min on 2 cores: NOCS-style videos (40-frame test videos), the one-stage
                   tracking net; 6 training shapes per class — measured with 24 it tracked worse
                   in the same 800 steps (5deg5cm 27.0 vs 52.4 on the same test videos). The MLP
                   head: the input is already in the previous box's frame, a prior an
                   equivariant head cannot use (it reached 5deg5cm 5.0 against 52.4).
=================  ==============================================================================
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

from ssconv_jax.common.config import config_to_dict
from ssconv_jax.data.synth.bop_scenes import SynthConfig, generate_bop_dataset
from ssconv_jax.data.synth.nocs_scenes import NocsSynthConfig, generate_nocs_dataset
from ssconv_jax.models.configs import (
    CategoryPoseConfig,
    EncoderConfig,
    HeadConfig,
    InstancePoseConfig,
    SteeringConfig,
    tracking_config,
)
from ssconv_jax.pipelines.category_run import CategoryLoss, CategoryRunConfig
from ssconv_jax.pipelines.driver import DemoConfig
from ssconv_jax.pipelines.instance_run import InstanceRunConfig
from ssconv_jax.pipelines.pose_refine import IcpRefine
from ssconv_jax.pipelines.pose_views import ViewConsensus
from ssconv_jax.pipelines.sensor_noise import SensorNoise
from ssconv_jax.pipelines.tracking_run import TrackingRunConfig
from ssconv_jax.training.config import TrainConfig

__all__ = ["BopDemoData", "NocsDemoData", "category_cpu", "category_gpu", "instance_cpu",
           "instance_cpu_weights", "instance_gpu", "tracking_cpu"]


def instance_cpu_weights() -> Path:
    """The trained weights of :func:`instance_cpu`'s demo run (``ssconv-jax export`` of its best
    checkpoint), shipped with the package: ``ssconv-jax predict --checkpoint demo``."""
    return Path(__file__).resolve().parents[1] / "weights" / "instance_cpu.msgpack"


@dataclass(frozen=True)
class BopDemoData:
    """A synthetic BOP dataset: ``n_train`` / ``n_test`` frames per object of ``objects``
    (None: the whole library), rendered with ``synth`` by ``workers`` processes (seed 0)."""

    objects: tuple[int, ...] | None
    n_train: int
    n_test: int
    synth: SynthConfig = field(default_factory=SynthConfig)
    workers: int = 2

    def present(self, root) -> bool:
        root = Path(root)
        return (root / "models" / "models_info.json").exists() and (root / "test").exists()

    def generate(self, root, progress: bool = True) -> str:
        info = generate_bop_dataset(root, self.n_train, self.n_test, self.objects, seed=0,
                                    config=self.synth, workers=self.workers, progress=progress)
        return f"  {info['frames']} in {info['seconds']:.0f} s"

    def test_root(self, root) -> Path:
        return Path(root)

    def describe(self) -> dict:
        return config_to_dict(self)


@dataclass(frozen=True)
class NocsDemoData:
    """A synthetic NOCS dataset (seed 0): ``n_train_scenes`` training videos and
    ``n_test_scenes`` test videos of ``frames_per_scene`` frames, rendered with ``synth``. With
    ``test_frames`` the test videos are that long and written as a second dataset under
    ``root/videos`` (whose train split is empty)."""

    n_train_scenes: int
    n_test_scenes: int
    frames_per_scene: int
    test_frames: int | None = None
    synth: NocsSynthConfig = field(default_factory=NocsSynthConfig)
    workers: int = 2

    def present(self, root) -> bool:
        return (Path(root) / "synth_info.json").exists()

    def generate(self, root, progress: bool = True) -> str:
        t0 = time.time()
        info = generate_nocs_dataset(root, self.n_train_scenes,
                                     0 if self.test_frames else self.n_test_scenes,
                                     self.frames_per_scene, seed=0, config=self.synth,
                                     workers=self.workers, progress=progress)
        if self.test_frames:
            generate_nocs_dataset(Path(root) / "videos", 0, self.n_test_scenes, self.test_frames,
                                  seed=1, config=self.synth, workers=self.workers,
                                  progress=progress)
        return f"  {info['frames']} frames in {time.time() - t0:.0f} s"

    def test_root(self, root) -> Path:
        videos = Path(root) / "videos"
        return videos if videos.exists() else Path(root)

    def describe(self) -> dict:
        return config_to_dict(self)


def instance_cpu() -> DemoConfig:
    """The instance demo on 2 CPU cores (see the module docstring)."""
    objects = (2, 4, 8, 11)
    run = InstanceRunConfig(
        objects=objects,
        model=InstancePoseConfig(
            encoder=EncoderConfig(n_points=256, grid=32, voxel_size=0.01, bn_momentum=0.9),
            head=HeadConfig(kind="mlp"), steering=SteeringConfig(levels=(0, 1), n_iter=2)),
        train=TrainConfig(steps=1400, batch_size=16, lr=0.01, decay_steps=400, log_every=25,
                          checkpoint_every=250, eval_every=250, out_dir=None),
        eval_samples=64, refine=IcpRefine(), views=ViewConsensus())
    data = BopDemoData(objects, n_train=250, n_test=40, workers=2,
                       synth=SynthConfig(elevation_deg=(10.0, 80.0), inplane_deg=(-30.0, 30.0)))
    return DemoConfig("cpu", run, data)


def instance_gpu() -> DemoConfig:
    """The instance demo on one GPU: the paper's clouds and head (see the module docstring)."""
    run = InstanceRunConfig(
        model=InstancePoseConfig(encoder=EncoderConfig(n_points=1024),
                                 head=HeadConfig(kind="equivariant")),
        train=TrainConfig(steps=30000, batch_size=32, lr=0.01, decay_steps=3000, log_every=100,
                          checkpoint_every=2000, eval_every=2000, out_dir=None),
        eval_samples=512)
    return DemoConfig("gpu", run, BopDemoData(None, n_train=1000, n_test=100, workers=8))


def category_cpu() -> DemoConfig:
    """The category-level demo on 2 CPU cores (see the module docstring)."""
    run = CategoryRunConfig(
        model=CategoryPoseConfig(
            encoder=EncoderConfig(n_points=256, grid=32, voxel_size=0.015, bn_momentum=0.9),
            head=HeadConfig(kind="mlp"), steering=SteeringConfig(levels=(0, 1), n_iter=2)),
        train=TrainConfig(steps=800, batch_size=16, lr=0.01, decay_steps=300, log_every=25,
                          checkpoint_every=400, eval_every=400, out_dir=None),
        eval_samples=96)
    data = NocsDemoData(n_train_scenes=30, n_test_scenes=6, frames_per_scene=16, workers=2,
                        synth=NocsSynthConfig(train_models=24))
    return DemoConfig("cpu", run, data)


def category_gpu() -> DemoConfig:
    """The category-level run of the original on one GPU (see the module docstring)."""
    run = CategoryRunConfig(
        model=CategoryPoseConfig(
            encoder=EncoderConfig(backbone="plain24", n_points=1024, grid=64, voxel_size=0.015),
            head=HeadConfig(kind="mlp"), steering=SteeringConfig(levels=None, n_iter=1)),
        train=TrainConfig(steps=100000, batch_size=64, lr=0.01, b1=0.5, decay_steps=10000,
                          log_every=100, checkpoint_every=5000, eval_every=5000, out_dir=None),
        augment_rot_deg=0.0, augment_trans_m=0.0, vote_weight=0.0, nocs_weight=1.0,
        loss=CategoryLoss.original(), sensor_noise=SensorNoise.off(), max_points=4096,
        eval_samples=512)
    data = NocsDemoData(n_train_scenes=200, n_test_scenes=12, frames_per_scene=16, workers=8,
                        synth=NocsSynthConfig(train_models=24))
    return DemoConfig("gpu", run, data)


def tracking_cpu() -> DemoConfig:
    """The tracking demo on 2 CPU cores (see the module docstring)."""
    base = TrackingRunConfig()
    run = dataclasses.replace(
        base,
        model=tracking_config(encoder={"n_points": 256, "bn_momentum": 0.9}, head={"kind": "mlp"}),
        train=TrainConfig(steps=800, batch_size=16, lr=0.01, decay_steps=300, log_every=25,
                          checkpoint_every=400, eval_every=0, out_dir=None))
    data = NocsDemoData(n_train_scenes=24, n_test_scenes=4, frames_per_scene=16, test_frames=40,
                        workers=2)
    return DemoConfig("cpu", run, data)

