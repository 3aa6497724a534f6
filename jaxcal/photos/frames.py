"""Images for the command line: reading, detection with progress, contours to padded arrays.

Pixels follow OpenCV (x right, y down, origin at the centre of the top-left pixel).
"""

import os
import sys
from pathlib import Path

import numpy as np

from .locate import padded_length


def progress(items, description: str):
    """Iterate `items` with a progress bar on standard error: tqdm when installed, otherwise
    one line per item (`description [i/n] item`)."""
    items = list(items)
    try:
        from tqdm import tqdm
    except ImportError:
        tqdm = None
    if tqdm is not None:
        yield from tqdm(items, desc=description, unit="image", file=sys.stderr, leave=False)
        return
    for i, item in enumerate(items, 1):
        print(f"{description} [{i}/{len(items)}] {item}", file=sys.stderr, flush=True)
        yield item


def read_image(path: str | os.PathLike) -> np.ndarray:
    """One image as `cv2.imread` gives it: `(H, W, 3)` BGR or `(H, W)` grey, uint8 or uint16.

    **Raises:** `OSError` naming the file when it is missing or OpenCV cannot decode it.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise OSError(f"{path}: no such image file")
    image = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR)
    if image is None:
        raise OSError(f"{path}: cannot read the image (not an image format OpenCV can decode)")
    return image


def detect_images(
    paths,
    *,
    description="detecting spheres",
    same_size=True,
    expected_size=None,
    **detect_options,
):
    """Read every image and detect its spheres, with a progress bar on standard error.

    **Arguments:**

    - `paths`: image files.
    - `same_size`: raise unless all images have the size of the first.
    - `expected_size`: `(width, height)` every image must have (e.g. a camera's), or None.
    - `detect_options`: passed to `jaxcal.detect_spheres` (`max_spheres`, `min_radius`, ...).

    **Returns:** `(images, contours, size)`: the images as read, for each image the list of
    `(N, 2)` outlines in pixels from `detect_spheres` (left to right), and `(width, height)` of
    the first image in pixels.

    **Raises:** `OSError` for an unreadable image; `ValueError` for a size that differs from
    the first image's.
    """
    from .detect import detect_spheres

    paths = [str(p) for p in paths]
    images, contours, size = [], [], None
    for path in progress(paths, description):
        image = read_image(path)
        h, w = image.shape[:2]
        if expected_size is not None and (w, h) != tuple(expected_size):
            raise ValueError(
                f"{path}: image is {w} x {h} px but the camera is for "
                f"{expected_size[0]} x {expected_size[1]} px images"
            )
        if size is None:
            size = (w, h)
        elif same_size and (w, h) != size:
            raise ValueError(
                f"{path}: image is {w} x {h} px but {paths[0]} is {size[0]} x {size[1]} px; "
                "all images of one camera must have the same size"
            )
        try:
            found = detect_spheres(image, **detect_options)
        except ValueError as error:
            raise ValueError(f"{path}: {error}") from None
        images.append(image)
        contours.append(found)
    return images, contours, size


def stack_contours(contours) -> tuple[np.ndarray, np.ndarray]:
    """Ragged outlines per image to the `(V, S, N, 2)` points and `(V, S, N)` mask of
    `calibrate`: contours padded to a common length `N` (a power of two) and images with fewer
    spheres padded with absent spheres (mask all False).

    **Arguments:** `contours`: for each of `V` images a list of `(N_i, 2)` arrays in pixels.
    """
    n_views = len(contours)
    n_spheres = max((len(c) for c in contours), default=0)
    longest = max((len(p) for c in contours for p in c), default=0)
    n_points = padded_length(longest)
    points = np.zeros((n_views, max(n_spheres, 1), n_points, 2))
    mask = np.zeros(points.shape[:-1], bool)
    for v, outlines in enumerate(contours):
        for s, p in enumerate(outlines):
            points[v, s, : len(p)] = p
            mask[v, s, : len(p)] = True
    return points, mask
