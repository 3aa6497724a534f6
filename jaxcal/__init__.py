"""jaxcal: differentiable camera calibration from images of spheres, in JAX.

The pipelines are here: `calibrate` / `calibrate_batch` (one camera), `calibrate_cameras` /
`calibrate_cameras_batch` (several cameras seeing the same spheres), `calibrate_images` (photos
of one camera), with `Status` in every result. The pieces they are built from live in
subpackages: `jaxcal.geometry` (conics, pencils, the sphere model, distortion, poses),
`jaxcal.refine` (solver, refinement, the Cramér–Rao bound), `jaxcal.synth` (synthetic rigs and
photos), `jaxcal.photos` (detection, sphere centres, camera files, reports), `jaxcal.studies`
and `jaxcal.baselines`.

A *rig* is the set of cameras calibrated together with the spheres they see: a one-camera rig
(its views, as in `calibrate_rig`, `synth.random_rig`, "rigs/s") or a multi-camera rig
(`calibrate_cameras_rig`, `RigCalibration`, `synth.random_camera_rig`).
"""

from . import baselines as baselines
from . import geometry as geometry
from . import photos as photos
from . import studies as studies
from . import synth as synth
from ._calibrate import Calibration as Calibration
from ._calibrate import calibrate as calibrate
from ._calibrate import calibrate_batch as calibrate_batch
from ._calibrate import calibrate_rig as calibrate_rig
from ._cameras import RigCalibration as RigCalibration
from ._cameras import calibrate_cameras as calibrate_cameras
from ._cameras import calibrate_cameras_batch as calibrate_cameras_batch
from ._cameras import calibrate_cameras_rig as calibrate_cameras_rig
from ._images import CalibrationRun as CalibrationRun
from ._images import calibrate_images as calibrate_images
from ._images import locate_images as locate_images
from ._rig_images import RigRun as RigRun
from ._rig_images import calibrate_rig_images as calibrate_rig_images
from ._status import Status as Status
from .geometry import centre_from_conic as centre_from_conic
from .geometry import cone_from_conic as cone_from_conic
from .geometry import conic_from_ellipse as conic_from_ellipse
from .geometry import distort as distort
from .geometry import ellipse_from_conic as ellipse_from_conic
from .geometry import fit_conic as fit_conic
from .geometry import generalized_eigenvalues as generalized_eigenvalues
from .geometry import intersect_line_conic as intersect_line_conic
from .geometry import is_ellipse as is_ellipse
from .geometry import normalize_conic as normalize_conic
from .geometry import polar as polar
from .geometry import pole as pole
from .geometry import project as project
from .geometry import rigid_fit as rigid_fit
from .geometry import rotation_error as rotation_error
from .geometry import sampson_distance as sampson_distance
from .geometry import sphere_conic as sphere_conic
from .geometry import translation_error as translation_error
from .geometry import vanishing_point as vanishing_point
from .geometry.pose import camera_centres as camera_centres
from .photos import Camera as Camera
from .photos import Rig as Rig
from .photos import RigCamera as RigCamera
from .photos import detect_spheres as detect_spheres
from .photos import load_camera as load_camera
from .photos import load_rig as load_rig
from .photos import read_frames as read_frames
from .photos import save_camera as save_camera
from .photos import save_rig as save_rig
from .photos import sphere_centre as sphere_centre
from .photos import write_report as write_report
from .photos.rig_report import write_rig_report as write_rig_report
from .refine import CramerRao as CramerRao
from .refine import crlb as crlb

__version__ = "0.1.0"
