"""The geometry of sphere images: conics, ellipse fits, pencils and vanishing points, the sphere
imaging model, OpenCV's radial distortion and rigid poses. Pure functions of one instance,
jit-, vmap- and grad-able; the pipelines in `jaxcal` are built from them.

Pixels follow OpenCV (x right, y down, origin at the centre of the top-left pixel); camera
frames x right, y down, z forward.
"""

from .conic import conic_from_ellipse as conic_from_ellipse
from .conic import ellipse_from_conic as ellipse_from_conic
from .conic import intersect_line_conic as intersect_line_conic
from .conic import is_ellipse as is_ellipse
from .conic import normalize_conic as normalize_conic
from .conic import polar as polar
from .conic import pole as pole
from .conic import sampson_distance as sampson_distance
from .distortion import distort as distort
from .distortion import project as project
from .distortion import undistort as undistort
from .ellipse import fit_conic as fit_conic
from .ellipse import fit_ellipse_geometric as fit_ellipse_geometric
from .pencil import generalized_eigenvalues as generalized_eigenvalues
from .pencil import vanishing_point as vanishing_point
from .pose import camera_centres as camera_centres
from .pose import rigid_fit as rigid_fit
from .pose import rotation_error as rotation_error
from .pose import translation_error as translation_error
from .sphere import centre_from_conic as centre_from_conic
from .sphere import cone_from_conic as cone_from_conic
from .sphere import contour_points as contour_points
from .sphere import contour_samples as contour_samples
from .sphere import sphere_conic as sphere_conic
