"""Write the notebooks of this folder from the cell sources below (outputs cleared).

    python3 notebooks/make_notebooks.py          # rewrite 01_..., 02_..., 03_... .ipynb
    python3 notebooks/make_notebooks.py --check  # exit 1 if a committed notebook differs

Edit the cells here, not in the .ipynb files: ``tests/test_notebooks.py`` checks that the
committed notebooks equal what this script writes (no outputs, execution counts null) and
executes each of them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import nbformat

HERE = Path(__file__).resolve().parent

# ------------------------------------------------------------------------------------------------
NB1 = [
    ("md", """# 1. Steerable kernels and equivariance

An SS-Conv kernel is a weighted sum of fixed *steerable basis kernels* (paper Eq. 7-8):

$$\\kappa^{kl,Jm}(x) = \\phi_m(|x|) \\sum_j C^{klJ}_{\\cdot\\cdot j} Y^J_j(x/|x|), \\qquad
\\phi_m(r) = e^{-(r-m)^2 / 2\\sigma^2}$$

for an input field of order $l$, an output field of order $k$, radial shell $m$ and harmonic
order $J \\in |k-l| \\ldots k+l$. Every basis kernel satisfies
$\\kappa(Rx) = D^k(R)\\,\\kappa(x)\\,D^l(R)^\\top$, so any convolution built from them commutes
with rotations. This notebook

1. plots basis kernels on a slice through the $3^3$ kernel,
2. checks the kernel identity numerically for a random (continuous) rotation,
3. convolves a sparse object, rotates it by a grid rotation, and shows that the output
   *vector* features rotate with it,
4. checks a small SS-Conv network under all 24 rotations of the grid.

Conventions (see `docs/conventions.md`): features are e3nn-jax `Irreps`, l = 1 is (x, y, z),
Wigner-D matrices come from `Irreps.D_from_matrix`."""),
    ("code", """%matplotlib inline
import e3nn_jax as e3nn
import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import ssconv_jax as sj
from ssconv_jax.core.basis import basis_elements
from ssconv_jax.models import SSConvNet

print("jax", jax.__version__, jax.devices())"""),
    ("md", """## Basis kernels

From one scalar input field (`0e`) to a scalar, a vector (`1o`) and an l = 2 field (`2e`).
The centre shell (m = 0) carries only J = 0, the outer shell (m = 1) J <= 3, so `0e -> 0e` has
two radial elements and `0e -> 1o`, `0e -> 2e` one each (J = 1, J = 2)."""),
    ("code", """irreps_in, irreps_out = e3nn.Irreps("1x0e"), e3nn.Irreps("1x0e + 1x1o + 1x2e")
print("learnable weights:", sj.num_basis(irreps_in, irreps_out))

# the slice z = 0 through the kernel's support, in voxel units (the lattice is {-1, 0, 1}^3)
u = np.linspace(-1.5, 1.5, 61)
X, Y = np.meshgrid(u, u, indexing="xy")
slice_pts = np.stack([X, Y, np.zeros_like(X)], -1)
B = np.asarray(sj.steerable_basis(irreps_in, irreps_out, slice_pts))  # (61, 61, n_basis, out, in)

# label the elements: output entry, then input entry, then (shell, J) - the weight order
labels, blocks = [], []
for (_, ir_o), sl in zip(irreps_out, irreps_out.slices(), strict=True):
    for el in basis_elements(irreps_in[0].ir, ir_o):
        labels.append(f"0e -> {ir_o}, shell {el.shell}, J={el.J}")
        blocks.append(sl)
print(len(labels), "basis kernels; B has shape", B.shape)

ncol = max(sl.stop - sl.start for sl in blocks)
fig, axes = plt.subplots(len(labels), ncol, figsize=(2.0 * ncol, 2.1 * len(labels)), squeeze=False)
vmax = np.abs(B).max()
for i, (label, sl) in enumerate(zip(labels, blocks, strict=True)):
    for c in range(ncol):
        ax = axes[i, c]
        ax.set_xticks([]), ax.set_yticks([])
        if c < sl.stop - sl.start:
            ax.imshow(B[:, :, i, sl.start + c, 0], origin="lower", cmap="RdBu_r", vmin=-vmax, vmax=vmax,
                      extent=(-1.5, 1.5, -1.5, 1.5))
            ax.set_title(f"component {c}", fontsize=8)
        else:
            ax.axis("off")
    axes[i, 0].set_ylabel(label, fontsize=8)
fig.suptitle("basis kernels on the slice z = 0 (voxel units)")
fig.tight_layout()"""),
    ("md", """## The kernel identity under a continuous rotation

$\\kappa(Rx) = D_{out}(R)\\,\\kappa(x)\\,D_{in}(R)^\\top$ for every rotation, not only the 24 grid
rotations: here for a random one, with input and output types up to l = 3."""),
    ("code", """a, b = sj.steerable_irreps((1, 1, 1)), sj.steerable_irreps((1, 1, 1, 1))  # l <= 2 -> l <= 3
R = e3nn.rand_matrix(jax.random.PRNGKey(1))
x = jax.random.normal(jax.random.PRNGKey(2), (64, 3))
lhs = sj.steerable_basis(a, b, x @ R.T)                                  # kappa(R x)
D_in, D_out = a.D_from_matrix(R), b.D_from_matrix(R)
rhs = jnp.einsum("ij,pnjk,lk->pnil", D_out, sj.steerable_basis(a, b, x), D_in)
print(f"{a} -> {b}: max |kappa(Rx) - D kappa(x) D^T| = {float(jnp.max(jnp.abs(lhs - rhs))):.2e}")
print("library check, 8 random rotations:", f"{sj.basis_equivariance_error(a, b):.2e}")"""),
    ("md", """## Features before and after a rotation

A flat L-shaped object (two voxel layers) on a 16^3 grid carries one scalar per voxel. A
`0e -> 1o` SS-Conv turns it into a vector field (here the kernel's single basis element:
vectors point along the local density gradient). Rotating the input by 90 degrees about z and
convolving gives the same field as convolving and then rotating both the sites and the vectors:
the convolution is equivariant."""),
    ("code", """grid = 16
occ = np.zeros((grid,) * 3, bool)
occ[4:12, 5:8, 7:9] = True     # the long bar of the L
occ[4:7, 8:12, 7:9] = True     # its short bar
coords = np.argwhere(occ).astype(np.int32)
st = sj.SparseTensor.from_coords(coords, np.ones((len(coords), 1), np.float32), (grid,) * 3, "1x0e",
                                 capacity=len(coords) + 4)
print(f"{int(st.num_active)} active sites of capacity {st.capacity}")

kernel = sj.steerable_kernel(jnp.ones(sj.num_basis("1x0e", "1x1o")), "1x0e", "1x1o")   # (3,3,3,1,3)
conv = jax.jit(lambda s: sj.sparse_conv(s, kernel, irreps_out="1x1o"))

Q = next(r for r in np.asarray(sj.grid_rotations()) if np.array_equal(r, [[0, -1, 0], [1, 0, 0], [0, 0, 1]]))
y = conv(st)                                  # features of the object
y_of_rotated = conv(sj.rotate_sparse(st, Q))   # convolve the rotated object
rotated_y = sj.rotate_sparse(y, Q)             # rotate the features (sites and vectors)
err = float(jnp.max(jnp.abs(y_of_rotated.to_dense() - rotated_y.to_dense())))
print(f"max |conv(Q x) - Q conv(x)| = {err:.2e}")


def quiver(ax, s, title):
    m = np.asarray(s.mask) & (np.asarray(s.coords)[:, 2] == 7)    # the lower layer
    c, f = np.asarray(s.coords)[m], np.asarray(s.features)[m]
    ax.scatter(c[:, 0], c[:, 1], s=90, marker="s", color="0.85")
    ax.quiver(c[:, 0], c[:, 1], f[:, 0], f[:, 1], angles="xy", scale_units="xy", scale=2.5, color="C3")
    ax.set_xlim(-1, grid), ax.set_ylim(-1, grid), ax.set_aspect("equal"), ax.set_title(title, fontsize=9)


fig, axes = plt.subplots(1, 3, figsize=(11, 3.8))
quiver(axes[0], y, "conv(x)")
quiver(axes[1], y_of_rotated, "conv(Q x): rotate, then convolve")
quiver(axes[2], rotated_y, "Q conv(x): convolve, then rotate")
fig.tight_layout()"""),
    ("md", """## A network under the 24 grid rotations

Blocks of SS-Conv + steerable batch norm + gate, with 2^3 average pooling after each stage
(which keeps exact equivariance while every pooled grid is even: here 16 -> 8 -> 4 -> 2; a
12^3 grid would pool 3 -> 1.5 at the last stage and lose it). `assert_equivariant` compares every level's
output for each of the 24 rotations (densified, so row order does not matter)."""),
    ("code", """hidden = sj.steerable_irreps((2, 1, 1))            # 2x0e + 1x1o + 1x2e
net = SSConvNet(stages=[[hidden], [hidden], ["2x0e + 1x1o"]], dropout=0.0)
feats = np.random.default_rng(0).normal(size=(len(coords), 1)).astype(np.float32)
st_rand = sj.SparseTensor.from_coords(coords, feats, (grid,) * 3, "1x0e", capacity=st.capacity)
variables = jax.jit(lambda k, s: net.init(k, s, train=False))(jax.random.PRNGKey(0), st_rand)
apply = jax.jit(lambda s: tuple(net.apply(variables, s, train=False)))
report = sj.assert_equivariant(apply, st_rand)
print(f"24 grid rotations, all levels: max abs error {report['max_abs']:.2e}, "
      f"relative {report['max_rel']:.2e}")
print("level shapes:", [lvl.spatial_shape for lvl in apply(st_rand)])"""),
    ("md", """Under a continuous rotation the *voxelisation* itself changes (voxel centres do not map to
voxel centres), so a network on a voxel grid is only approximately equivariant there; the
kernels are exact. The pose notebook (03) and `docs/conventions.md` say more."""),
]

# ------------------------------------------------------------------------------------------------
NB2 = [
    ("md", """# 2. Sparse tensors and rulebooks

A `SparseTensor` is a fixed-capacity list of active voxels: `coords (capacity, 3) int32`,
`features (capacity, C)`, `mask (capacity,) bool` on a static `spatial_shape`. A *rulebook*
lists, for each of the 27 kernel offsets, the (input row, output row) pairs that it connects;
`sparse_conv` gathers, multiplies by that offset's kernel slice and sums into the outputs.
Built once per resolution level, one rulebook serves every convolution of the level.

This notebook builds a sparse tensor from a sphere shell, looks at its rulebook, checks
`sparse_conv` against the dense `lax.conv_general_dilated` and times both at a few grid sizes."""),
    ("code", """%matplotlib inline
import time

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import ssconv_jax as sj


def shell(grid, radius, thickness=0.75):
    \"\"\"Voxels (N, 3) of a sphere shell: the sparsity of an object's surface.\"\"\"
    g = np.stack(np.meshgrid(*[np.arange(grid)] * 3, indexing="ij"), -1).reshape(-1, 3)
    r = np.linalg.norm(g + 0.5 - grid / 2, axis=1)
    return g[np.abs(r - radius) < thickness].astype(np.int32)"""),
    ("md", """## A sparse tensor

Padding rows (beyond the active sites) have `mask == False`, zero features and the sentinel
coordinate `spatial_shape`; every operation keeps them inert."""),
    ("code", """grid = 16
coords = shell(grid, 5.0)
irreps = sj.steerable_irreps((2, 1))          # 2x0e + 1x1o: 5 channels
feats = np.random.default_rng(0).normal(size=(len(coords), irreps.dim)).astype(np.float32)
st = sj.SparseTensor.from_coords(coords, feats, (grid,) * 3, irreps, capacity=len(coords) + 16)
print(f"capacity {st.capacity}, active {int(st.num_active)}, irreps {st.irreps}, grid {st.spatial_shape}")
print("coords", st.coords.shape, st.coords.dtype, " features", st.features.shape, " mask", st.mask.shape)
print("a padding row:", np.asarray(st.coords[-1]), np.asarray(st.features[-1]), bool(st.mask[-1]))
dense = st.to_dense()
print(f"dense {dense.shape}: {int(st.num_active)} of {grid ** 3} voxels active "
      f"({100 * int(st.num_active) / grid ** 3:.1f} %)")

ax = plt.figure(figsize=(4, 4)).add_subplot(projection="3d")
c = np.asarray(st.coords)[np.asarray(st.mask)]
ax.scatter(*c.T, c=np.asarray(st.features)[np.asarray(st.mask), 0], cmap="viridis", s=8)
ax.set_title("active sites, coloured by the first scalar channel", fontsize=9)"""),
    ("md", """## Capacities are static; overflow is never silent

Under `jit` every shape is fixed, so each tensor and rulebook has a capacity. A dilating
convolution activates the neighbours of every site, so its output needs more rows than its
input; too small an output capacity sets the `overflow` flag, which raises
`CapacityOverflowError` eagerly, or on `.check()` of a jitted result, instead of dropping
sites."""),
    ("code", """for name, build in (("eager", sj.conv_rulebook),
                   ("jitted + check()", jax.jit(sj.conv_rulebook, static_argnames=("mode", "out_capacity")))):
    try:
        rb_small = build(st, mode="dilating", out_capacity=st.capacity)
        print(name, ": overflow flag", bool(rb_small.overflow))
        rb_small.check()
    except sj.CapacityOverflowError as err:
        print(name, ": CapacityOverflowError:", err)"""),
    ("md", """## The rulebook

A submanifold convolution keeps the input sites as outputs; the dilating mode also activates
their neighbours. The centre offset is the identity (no pair list, a plain matmul); each of the
other 26 offsets has a pair list of static length `pair_capacity`. `tight_pair_capacity` sizes
those lists from a representative (concrete) rulebook."""),
    ("code", """rb = sj.conv_rulebook(st)
print(f"submanifold: {rb.num_offsets} offsets, {int(rb.num_pairs)} pairs, pair capacity {rb.pair_capacity}, "
      f"output capacity {rb.out_capacity}")
rb_tight = sj.conv_rulebook(st, pair_capacity=sj.tight_pair_capacity(rb))
print(f"tight pair capacity: {rb_tight.pair_capacity}")
dil = sj.conv_rulebook(st, mode="dilating", out_capacity=4 * st.capacity)
print(f"dilating: {int(dil.num_pairs)} pairs, {int(jnp.sum(dil.out_mask))} output sites "
      f"(from {int(st.num_active)} inputs)")

offsets = sj.kernel_offsets()                   # (27, 3), raster order like the kernel's DHW axes
fig, ax = plt.subplots(figsize=(8, 2.6))
ax.bar(np.arange(27), np.asarray(rb.counts), color=["C3" if not o.any() else "C0" for o in offsets])
ax.set_xticks(np.arange(27), [''.join('-0+'[v + 1] for v in o) for o in offsets], rotation=90, fontsize=7)
ax.set_ylabel("pairs"), ax.set_title("submanifold pairs per kernel offset (red: the centre)", fontsize=9)
fig.tight_layout()"""),
    ("md", """## Sparse = dense at the active sites

`sparse_conv` equals `jax.lax.conv_general_dilated` (padding "SAME") on the densified grid at
its output sites, for any kernel - here a random steerable kernel."""),
    ("code", """w = jax.random.normal(jax.random.PRNGKey(0), (sj.num_basis(irreps, irreps),))
K = sj.steerable_kernel(w, irreps, irreps)                      # (3, 3, 3, C_in, C_out)
y_sparse = sj.sparse_conv(st, K, rulebook=rb, irreps_out=irreps).to_dense()
y_dense = jax.lax.conv_general_dilated(dense[None], K, (1, 1, 1), "SAME",
                                       dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))[0]
active = (jnp.abs(dense).sum(-1, keepdims=True) > 0)
print(f"max |sparse - dense| at active sites: {float(jnp.max(jnp.abs(y_sparse - y_dense * active))):.2e} "
      f"(outputs up to {float(jnp.max(jnp.abs(y_dense))):.2f})")"""),
    ("md", """## Timing: sparse vs dense

The same layer (16 channels, `4x0e + 4x1o`) on sphere shells of growing grids. The sparse
cost follows the number of active sites (~ grid^2 for a surface), the dense cost the grid
volume (~ grid^3). Small sizes so that this runs in seconds on a laptop CPU; rulebooks are
built once per size, outside the timed call, as in a network."""),
    ("code", """def median_time(fn, *args, repeats=5):
    jax.block_until_ready(fn(*args))   # compile
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return float(np.median(times))


irr = sj.steerable_irreps((4, 4))
K16 = sj.steerable_kernel(jax.random.normal(jax.random.PRNGKey(1), (sj.num_basis(irr, irr),)), irr, irr)
dense_fn = jax.jit(lambda x, k: jax.lax.conv_general_dilated(
    x[None], k, (1, 1, 1), "SAME", dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))[0])
rows = []
for g in (16, 24, 32, 40):
    c = shell(g, 0.35 * g)
    f = np.random.default_rng(g).normal(size=(len(c), irr.dim)).astype(np.float32)
    s = sj.SparseTensor.from_coords(c, f, (g,) * 3, irr, capacity=len(c))
    rule = sj.conv_rulebook(s)
    sparse_fn = jax.jit(lambda feats, k, rule=rule: sj.apply_rulebook(feats, rule, k))
    t_s, t_d = median_time(sparse_fn, s.features, K16), median_time(dense_fn, s.to_dense(), K16)
    rows.append((g, len(c), t_s, t_d))
    print(f"grid {g:3d}^3: {len(c):6d} sites   sparse {1e3 * t_s:7.2f} ms   dense {1e3 * t_d:8.2f} ms   "
          f"dense / sparse {t_d / t_s:5.1f}x")

g, n, ts, td = map(np.asarray, zip(*rows, strict=True))
fig, ax = plt.subplots(figsize=(5, 3.5))
ax.plot(g, 1e3 * ts, "o-", label="sparse_conv (rulebook cached)")
ax.plot(g, 1e3 * td, "s-", label="lax.conv_general_dilated (dense grid)")
ax.set_xlabel("grid size per axis"), ax.set_ylabel("median time per layer (ms)"), ax.set_yscale("log")
ax.legend(), ax.grid(alpha=0.3), ax.set_title("one 16-channel layer on a sphere shell", fontsize=9)
fig.tight_layout()"""),
    ("md", """On this project's 2-core CPU the full benchmark (`benchmarks/conv_layer.py`, batch 32, ~100k
sites) measures the sparse layer 137x faster than the dense one at 64 channels; see
`benchmarks/README.md`."""),
]

# ------------------------------------------------------------------------------------------------
NB3 = [
    ("md", """# 3. Instance-level pose estimation, end to end

Synthetic RGB-D frames of one object in the BOP layout -> segmented clouds -> a (tiny) SS-Conv
pose network trained for a few dozen steps -> predicted vs true pose in 3D.

**This is a demonstration of the API, not of accuracy**: a tiny backbone, 128-point clouds and
30 steps on a CPU in well under a minute. The loss goes down, but the poses are far from the
paper's. `ssconv-jax demo` (about 15 minutes on 2 cores) trains the real configuration; the
README gives its measured accuracy on held-out frames."""),
    ("code", """%matplotlib inline
import tempfile
import time
import warnings
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from ssconv_jax.data.batching import collate, make_example
from ssconv_jax.data.synth.bop_scenes import generate_bop_dataset
from ssconv_jax.models.backbones import BackboneSpec
from ssconv_jax.pipelines.instance_run import (
    InstanceRunConfig,
    evaluate_instance,
    load_instance_model,
    load_split,
    train_instance,
)
from ssconv_jax.pipelines.instance_task import make_predictor
from ssconv_jax.training.run_files import read_log

warnings.filterwarnings("ignore", message="IProgress not found")  # tqdm without ipywidgets
work = Path(tempfile.mkdtemp(prefix="ssconv_nb3_"))
t_start = time.time()"""),
    ("md", """## Data

`generate_bop_dataset` renders textured meshes with a pinhole camera and writes RGB, depth,
masks, camera and ground-truth poses exactly as a BOP dataset (see `shared/notes/DATASETS.md`),
so the same readers serve real LineMOD. Object 4 is an asymmetric "camera" (scored with ADD;
symmetric objects use ADD-S)."""),
    ("code", """t = time.time()
info = generate_bop_dataset(work / "data", n_train=48, n_test=8, objects=(4,), seed=0, workers=1,
                            progress=False)
print(f"{info['frames']} in {time.time() - t:.1f} s under {work / 'data'}")
train_samples = load_split(work / "data", "train", progress=False)
test_samples = load_split(work / "data", "test", progress=False)
s = train_samples[0]
print(f"{len(train_samples)} training clouds, {len(test_samples)} test clouds; one has "
      f"{len(s.points)} points (metres, OpenCV camera frame), obj_id {s.obj_id}")"""),
    ("md", """## A tiny network and a short training run

`BackboneSpec` describes a backbone as stages of blocks, each block the multiplicities of its
output irreps per l (here l <= 3). Two stages with 2^3 pooling between them on a 16^3 grid of
2 cm voxels, the MLP head, one stage of pose estimation (no Feature-Steering refinement) - all
to keep compilation and training within a minute on a CPU."""),
    ("code", """spec = BackboneSpec("nb_tiny", (((2, 2, 1, 1),), ((4, 2, 2, 1),)))
run = InstanceRunConfig.from_dict({
    "model": {"encoder": {"backbone": {"name": spec.name, "stages": spec.stages}, "voxel_size": 0.02,
                          "grid": 16, "n_points": 128, "bn_momentum": 0.9, "dropout": 0.0},
              "head": {"kind": "mlp", "hidden": [32]},
              "steering": None},  # one stage
    "train": {"steps": 30, "batch_size": 8, "lr": 0.01, "log_every": 5, "checkpoint_every": 30},
    "n_model_points": 64, "val_fraction": 0.0,
})
t = time.time()
trained = train_instance(run, work / "run", samples=train_samples, progress=False)
print(f"trained {trained['summary']['steps']} steps in {time.time() - t:.0f} s "
      f"(compilation included), final loss {trained['summary']['final_loss']:.3f}")

rows = [r for r in read_log(work / "run" / "log.jsonl") if "loss" in r]
fig, ax = plt.subplots(figsize=(5, 3))
ax.plot([r["step"] for r in rows], [r["loss"] for r in rows], "o-", ms=3)
ax.set_xlabel("step"), ax.set_ylabel("training loss (mean of 5 steps)"), ax.grid(alpha=0.3)
fig.tight_layout()
assert rows[-1]["loss"] < rows[0]["loss"], "the loss should go down"
print(f"loss: first logged {rows[0]['loss']:.3f} -> last {rows[-1]['loss']:.3f}")"""),
    ("md", """## Evaluation and a 3D picture

`evaluate_instance` scores the run on the held-out test frames (ADD < 10 % of the diameter). The
plot shows one observed test cloud with the object's model points placed at the true and at the
predicted pose, and both poses' axes (x red, y green, z blue; solid true, dashed predicted)."""),
    ("code", """res = evaluate_instance(work / "run", samples=test_samples, which="latest", progress=False,
                        batch_size=8)
print(f"mean ADD(-S) accuracy on {len(res.rows)} test clouds: {100 * res.mean_accuracy:.1f} % "
      "(a few dozen steps of a tiny network: expect little)")

net, variables, cfg = load_instance_model(work / "run", which="latest")
predict = make_predictor(net, variables)
n_points = cfg.model.encoder.n_points
batch = collate([make_example(s, np.random.default_rng(0), n_points, 256) for s in test_samples])
R_pred, t_pred = predict(batch)
i = 0
R_true, t_true, cloud, model = batch["R"][i], batch["t"][i], batch["points"][i], batch["model_points"][i]
rot_err = np.degrees(np.arccos(np.clip((np.trace(R_pred[i].T @ R_true) - 1) / 2, -1, 1)))
print(f"sample {i}: rotation error {rot_err:.1f} deg, translation error "
      f"{1000 * np.linalg.norm(t_pred[i] - t_true):.1f} mm")

ax = plt.figure(figsize=(6, 6)).add_subplot(projection="3d")
ax.scatter(*cloud.T, s=4, c="0.5", label="observed cloud")
ax.scatter(*(model @ R_true.T + t_true).T, s=3, c="C2", alpha=0.5, label="model at true pose")
ax.scatter(*(model @ R_pred[i].T + t_pred[i]).T, s=3, c="C3", alpha=0.5, label="model at predicted pose")
L = 0.6 * np.ptp(model, axis=0).max()
for R, t, style in ((R_true, t_true, "-"), (R_pred[i], t_pred[i], "--")):
    for k, color in enumerate("rgb"):
        ax.plot(*np.stack([t, t + L * R[:, k]]).T, style, color=color, lw=2)
shown = np.concatenate([cloud, model @ R_true.T + t_true, model @ R_pred[i].T + t_pred[i]])
mid, half = shown.mean(0), 0.55 * np.ptp(shown, axis=0).max()
ax.set_xlim(mid[0] - half, mid[0] + half), ax.set_ylim(mid[1] - half, mid[1] + half)
ax.set_zlim(mid[2] - half, mid[2] + half), ax.set_box_aspect((1, 1, 1))   # metres on every axis
ax.set_xlabel("x (m)"), ax.set_ylabel("y (m)"), ax.set_zlabel("z (m)")
ax.legend(loc="upper left", fontsize=8)
ax.set_title("true (solid) vs predicted (dashed) pose axes", fontsize=9)
print(f"notebook total: {time.time() - t_start:.0f} s")"""),
]

NOTEBOOKS = {
    "01_steerable_kernels.ipynb": NB1,
    "02_sparse_tensors_rulebooks.ipynb": NB2,
    "03_instance_pose.ipynb": NB3,
}


def build(cells) -> nbformat.NotebookNode:
    """A notebook (v4, outputs cleared) from ("md" | "code", source) pairs."""
    nb = nbformat.v4.new_notebook()
    nb.metadata["kernelspec"] = {"display_name": "Python 3", "language": "python", "name": "python3"}
    nb.metadata["language_info"] = {"name": "python"}
    for i, (kind, source) in enumerate(cells):
        cell = nbformat.v4.new_markdown_cell(source) if kind == "md" else nbformat.v4.new_code_cell(source)
        cell["id"] = f"cell-{i:02d}"  # stable ids: regenerating gives identical files
        nb.cells.append(cell)
    nbformat.validate(nb)
    return nb


def render(cells) -> str:
    return nbformat.writes(build(cells)) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only compare with the committed files")
    args = parser.parse_args(argv)
    stale = []
    for name, cells in NOTEBOOKS.items():
        path, text = HERE / name, render(cells)
        if args.check:
            if not path.exists() or path.read_text() != text:
                stale.append(name)
        else:
            path.write_text(text)
            print("wrote", path)
    if stale:
        print("out of date (run python3 notebooks/make_notebooks.py):", ", ".join(stale))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
