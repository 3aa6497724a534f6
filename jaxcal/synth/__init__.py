"""Synthetic data with ground truth: one camera's rigs of views and spheres, rigs of several
cameras, rendered photos, and the demo's photo sets.

Every generator of contours takes one rig and a PRNG key and is jit/vmap-able, so thousands of
rigs are one call: `jax.vmap(lambda k: synth.random_rig(k))(jax.random.split(key, 10_000))`.
"""

from ..geometry.sphere import contour_points as contour_points
from ..geometry.sphere import contour_samples as contour_samples
from .camera_rigs import CameraRig as CameraRig
from .camera_rigs import random_camera_rig as random_camera_rig
from .demo import DEMO_K as DEMO_K
from .demo import render_set as render_set
from .demo import sphere_layout as sphere_layout
from .demo import write_set as write_set
from .render import render as render
from .rigs import Rig as Rig
from .rigs import make_rig as make_rig
from .rigs import random_intrinsics as random_intrinsics
from .rigs import random_rig as random_rig
from .rigs import random_spheres as random_spheres
