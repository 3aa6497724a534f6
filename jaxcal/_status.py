"""The one status enum of jaxcal: per rig (`Calibration.status`) and per sphere image."""

import enum


class Status(enum.IntEnum):
    """Outcome of a calibration, or of one sphere image within it. 0 is success.

    The batched API never raises: it reports these per rig (and per sphere image in
    `Calibration.sphere_status`) with finite outputs. The eager API raises `ValueError` for the
    failures instead, naming the cause and the offending view and sphere image.
    """

    OK = 0
    """Calibrated from every sphere image given (each DUPLICATE image used once)."""
    ABSENT = 1
    """(Sphere images only.) No valid point: the mask is all False. Not a fault."""
    NON_FINITE_INPUT = 2
    """A valid point is NaN or inf; that sphere image was left out."""
    TOO_FEW_POINTS = 3
    """A present sphere image has fewer than 5 valid points; it was left out."""
    NOT_AN_ELLIPSE = 4
    """A sphere image's points do not determine a real ellipse: collinear points, fewer than 5
    distinct points, or points whose best-fitting conic is a hyperbola or parabola (the direct
    fit would force an ellipse on them); it was left out."""
    TOO_FEW_SPHERES = 5
    """Too few usable support planes for the unknowns of ω. Each plane gives two constraints and
    its vanishing line needs two other sphere images: at least 3 sphere images in all, and 3
    usable planes (5 unknowns) without constraints, 2 with zero skew, 1 with zero skew and a
    known principal point. `planes="first"` uses one plane per view with 3 sphere images."""
    DEGENERATE_CONFIGURATION = 6
    """Enough sphere images, but the constraints do not determine ω: sphere centres collinear
    with the camera centre (no vanishing point), or every sphere centre in one plane through the
    camera centre (all vanishing points coincide, so no vanishing line), or every support plane
    the same."""
    NOT_POSITIVE_DEFINITE = 7
    """The least-squares ω is not positive definite (too much noise for the configuration);
    K is the identity."""
    UNDETERMINED = 8
    """(Refinement.) A focal length's relative standard deviation exceeds 5 %: the values are
    returned but the data do not determine them."""
    NOT_CONVERGED = 9
    """(Refinement.) The optimiser stopped at its step limit."""
    POOR_FIT = 10
    """The contours do not fit the model: a sphere image's residual to the calibrated sphere
    image exceeds its own ellipse fit's by more than noise explains (`Calibration.fit_excess`
    above `POOR_FIT_THRESHOLD`): a contour matched to the wrong sphere, an object that is not a
    sphere, an occluded contour. Per sphere image in `sphere_status` (the image was used); per
    rig when any image is flagged and the rig was otherwise OK or UNDETERMINED (the eager API
    then warns of both). The values are returned."""
    DUPLICATE = 11
    """(Sphere images only.) The sphere image is the same as an earlier one (in view-major
    order): its fitted conic equals that one's within `jaxcal._prepare.DUPLICATE_TOLERANCE`
    (relative), as when the same photo or outline is given twice. It was left out, so that it
    is used once: a repeated outline adds no information, would make the standard deviations
    overconfident, and two equal conics have no vanishing point. Not a fault: the rig's
    status does not change; the eager API warns naming the view and sphere image."""


SPHERE_FAULTS = (Status.NON_FINITE_INPUT, Status.TOO_FEW_POINTS, Status.NOT_AN_ELLIPSE)
"""Per-image statuses that fail the rig. ABSENT and DUPLICATE leave an image out without a
fault; POOR_FIT marks a used image."""


def status_name(value) -> str:
    """The `Status` name of an int (or 0-d array); the number itself when it is not a status."""
    number = int(value.item() if hasattr(value, "item") else value)
    try:
        return Status(number).name
    except ValueError:
        return str(number)
