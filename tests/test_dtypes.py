"""Input dtypes: half precision converted to float32 with a warning, integers to the default
float, bool / complex / object / strings refused naming the dtype (points, radii,
principal_point, K); and float32 calibration: the linear path within 2x float64's error, the
refinement converged at the Cramér–Rao bound."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcal
from jaxcal import synth
from jaxcal._inputs import as_points, check_extras

RIG = synth.random_rig(jax.random.PRNGKey(7), 3, 3, 60, noise_px=0.5)
POINTS = np.asarray(RIG.points)


@pytest.mark.parametrize("dtype", [np.float16, jnp.bfloat16])
def test_half_precision_points_become_float32_with_a_warning(dtype):
    with pytest.warns(UserWarning, match=f"points of dtype {np.dtype(dtype).name} are converted"):
        pts, _ = as_points(POINTS.astype(dtype), None, batch=False)
    assert pts.dtype == jnp.float32
    np.testing.assert_array_equal(pts, POINTS.astype(dtype).astype(np.float32))


@pytest.mark.parametrize("dtype", [np.int16, np.int64, np.uint16])
def test_integer_points_become_the_default_float(dtype, recwarn):
    pts, _ = as_points(np.round(POINTS).astype(dtype), None, batch=False)
    assert pts.dtype == jnp.result_type(float) == jnp.float64
    assert not [w for w in recwarn if "dtype" in str(w.message)]


@pytest.mark.parametrize(
    ("dtype", "kind"),
    [(bool, "bool"), (np.complex64, "complex"), (np.complex128, "complex"), (object, "object")],
)
def test_refused_points_name_the_dtype(dtype, kind):
    with pytest.raises(ValueError, match=rf"points must be a real.*dtype \w+ \({kind}\)"):
        jaxcal.calibrate(POINTS.astype(dtype))
    with pytest.raises(ValueError, match=rf"dtype \w+ \({kind}\): pass float32 or float64"):
        jaxcal.calibrate_batch(POINTS[None].astype(dtype))


def test_refused_strings_and_ragged():
    with pytest.raises(ValueError, match=r"dtype str\w* \(string\)"):
        as_points(POINTS.astype(str), None, batch=False)
    with pytest.raises(ValueError, match="points must be a real array"):
        as_points([[1.0, 2.0], [1.0]], None, batch=False)


EXTRAS = {"principal_point": (320.0, 240.0), "radii": (1.0, 2.0, 1.0), "K": np.asarray(RIG.K)}


@pytest.mark.parametrize("name", list(EXTRAS))
def test_extras_dtypes(name, recwarn):
    """radii, principal_point, K: half precision warned, integers and floats taken in the
    points' dtype, bool and complex refused naming the dtype."""
    pts, _ = as_points(POINTS, None, batch=False)
    value = np.asarray(EXTRAS[name])

    def extra(v):
        kwargs = {"principal_point": None, "radii": None, "K": None, name: v}
        out = check_extras(pts, kwargs["principal_point"], kwargs["radii"], kwargs["K"], False)
        return out[list(EXTRAS).index(name)][0]

    with pytest.warns(UserWarning, match=f"{name} of dtype float16 are converted"):
        assert extra(value.astype(np.float16)).dtype == pts.dtype
    assert extra(np.round(value).astype(np.int32) if name != "K" else value).dtype == pts.dtype
    for dtype, kind in ((bool, "bool"), (np.complex128, "complex")):
        with pytest.raises(ValueError, match=rf"{name} must be a real.*dtype \w+ \({kind}\)"):
            extra(value.astype(dtype))
    with pytest.raises(ValueError, match=rf"{name} must be a real.*dtype object \(object\)"):
        extra(object())


def test_float16_points_calibrate_as_float32():
    """End to end: float16 points (warned) give the float32 calibration of the same values."""
    half = POINTS.astype(np.float16)
    with pytest.warns(UserWarning, match="float16"):
        cal = jaxcal.calibrate_batch(half[None])
    ref = jaxcal.calibrate_batch(half.astype(np.float32)[None])
    assert cal.K.dtype == jnp.float32
    np.testing.assert_array_equal(cal.K, ref.K)


@pytest.fixture(scope="module")
def rigs32():
    """32 rigs at σ = 0.1 and 0.5 px (3 views x 3 spheres x 100 points), refined in float32
    and float64."""
    out = {}
    for sigma in (0.1, 0.5):
        keys = jax.random.split(jax.random.PRNGKey(11), 32)
        rigs = jax.vmap(lambda k, s=sigma: synth.random_rig(k, 3, 3, 100, noise_px=s))(keys)
        for dtype in (jnp.float32, jnp.float64):
            pts = rigs.points.astype(dtype)
            out[sigma, dtype] = (
                jaxcal.calibrate_batch(pts, rigs.mask),
                jaxcal.calibrate_batch(pts, rigs.mask, refine=True),
            )
        out[sigma] = rigs
    return out


@pytest.mark.parametrize("sigma", [0.1, 0.5])
def test_float32_refinement_converges_to_the_float64_minimum(rigs32, sigma):
    """float32 refinement ends OK (rounding-aware stop) wherever float64 does, within a tenth
    of the reported σ of the float64 estimate; the linear path within 2x float64's error."""
    rigs = rigs32[sigma]
    (lin32, ref32), (lin64, ref64) = rigs32[sigma, jnp.float32], rigs32[sigma, jnp.float64]
    assert ref32.K.dtype == jnp.float32
    ok64 = np.asarray(ref64.status) == jaxcal.Status.OK
    assert ok64.mean() > 0.9
    np.testing.assert_array_equal(np.asarray(ref32.status)[ok64], jaxcal.Status.OK)
    for name, (i, j) in {"fx": (0, 0), "fy": (1, 1), "u0": (0, 2), "v0": (1, 2)}.items():
        gap = np.abs(np.asarray(ref32.K[:, i, j], float) - np.asarray(ref64.K[:, i, j]))
        assert np.all(gap[ok64] < 0.1 * np.asarray(ref64.std[name])[ok64]), name
    both = (np.asarray(lin32.status) == 0) & (np.asarray(lin64.status) == 0)
    assert both.mean() > 0.9
    err32 = np.asarray(lin32.K, float)[both] - np.asarray(rigs.K)[both]
    err64 = np.asarray(lin64.K)[both] - np.asarray(rigs.K)[both]
    assert np.sqrt(np.mean(err32**2)) < 2 * np.sqrt(np.mean(err64**2))
