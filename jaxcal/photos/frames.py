"""Images for the command line: reading images and video frames, detection with progress,
contours to padded arrays.

Pixels follow OpenCV (x right, y down, origin at the centre of the top-left pixel).
"""

import glob
import hashlib
import os
import sys
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .locate import padded_length

VIDEO_SUFFIXES = (
    ".mp4", ".m4v", ".avi", ".mov", ".mkv", ".webm", ".wmv", ".flv", ".mpg", ".mpeg", ".mts",
    ".m2ts", ".ts", ".3gp", ".ogv",
)  # fmt: skip
"""File endings read as videos (through `cv2.VideoCapture`); any other file is an image."""

IMAGE_SUFFIXES = (
    ".png", ".jpg", ".jpeg", ".jpe", ".tif", ".tiff", ".bmp", ".dib", ".webp", ".jp2", ".pbm",
    ".pgm", ".ppm", ".pnm", ".pfm", ".pxm", ".sr", ".ras", ".exr", ".hdr", ".pic",
)  # fmt: skip
"""File endings taken from a folder of images (those `cv2.imread` decodes)."""


def progress(items, description: str, *, total=None, unit="image"):
    """Iterate `items` with a progress bar on standard error: tqdm when installed, otherwise
    one line per item (`description [i/n] item`). `total`: the number of items when `items`
    is an iterator (None: it is listed first, or unknown for an endless one)."""
    if total is None:
        items = list(items)
        total = len(items)
    try:
        from tqdm import tqdm
    except ImportError:
        tqdm = None
    if tqdm is not None:
        yield from tqdm(
            items, desc=description, total=total, unit=unit, file=sys.stderr, leave=False
        )
        return
    for i, item in enumerate(items, 1):
        shown = item[0] if isinstance(item, tuple) else item
        print(f"{description} [{i}/{total or '?'}] {shown}", file=sys.stderr, flush=True)
        yield item


def is_video(path: str | os.PathLike) -> bool:
    """Whether a path names a video file (by its ending, `VIDEO_SUFFIXES`)."""
    return Path(path).suffix.lower() in VIDEO_SUFFIXES


def frame_range(frames) -> tuple[int, int | None]:
    """`frames` as `(start, stop)`: None (all), `(A, B)`, or a string `"A:B"` (either side may
    be empty: `"A:"` from A on, `":B"` up to B), frames `A ≤ k < B` (`stop` None: to the end).

    **Raises:** `ValueError` for a range that is not two non-negative whole numbers with
    `A < B`.
    """
    if frames is None:
        return 0, None
    text = frames
    if isinstance(frames, str):
        parts = frames.split(":")
        if len(parts) != 2:
            raise ValueError(f"frames must be 'A:B' (frames A <= k < B), got {frames!r}")
        try:
            frames = tuple(int(p) if p.strip() else None for p in parts)
        except ValueError:
            raise ValueError(f"frames must be 'A:B' with whole numbers, got {text!r}") from None
    try:
        start, stop = frames
    except (TypeError, ValueError):
        raise ValueError(f"frames must be (A, B) or 'A:B', got {text!r}") from None
    start = 0 if start is None else start
    for value in (start, stop):
        if value is not None and (isinstance(value, bool) or int(value) != value):
            raise ValueError(f"frames must be whole numbers, got {text!r}")
    start = int(start)
    stop = None if stop is None else int(stop)
    if start < 0 or (stop is not None and stop <= start):
        raise ValueError(f"bad frame range {text!r}: need 0 <= A < B (frames A <= k < B)")
    return start, stop


def _every(every) -> int:
    if isinstance(every, bool) or not isinstance(every, (int, np.integer)) or every < 1:
        raise ValueError(f"every must be a positive whole number, got {every!r}")
    return int(every)


def _image_files(path: str) -> list[Path]:
    """The images of a folder (sorted by name) or of a glob pattern (sorted), or the file."""
    p = Path(path)
    if p.is_dir():
        return sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES)
    if p.exists():
        return [p]
    if glob.has_magic(path):
        return sorted(Path(f) for f in glob.glob(path) if Path(f).is_file())
    raise OSError(f"{path}: no such file, folder or pattern")


def _video_frames(path: str, capture, start: int, stop, every: int):
    try:
        k = 0
        while stop is None or k < stop:
            keep = k >= start and (k - start) % every == 0
            if keep:
                ok, image = capture.read()
            else:
                ok, image = capture.grab(), None  # no decode into an image for skipped frames
            if not ok:
                break
            if keep:
                yield k, image
            k += 1
    finally:
        capture.release()


def read_frames(path: str | os.PathLike, *, every: int = 1, frames=None):
    """The frames of a video file, a folder of images or a glob pattern, one at a time.

    A video (an ending in `VIDEO_SUFFIXES`) is read through `cv2.VideoCapture`; a folder gives
    its images sorted by name, a pattern (`"shots/*.png"`) the matching files sorted; a single
    image file is one frame.

    **Arguments:**

    - `path`: the video file, folder or pattern.
    - `every`: keep every `every`-th frame (of those in `frames`, the first one kept).
    - `frames`: `(A, B)` or `"A:B"`: keep frames `A ≤ k < B` only; None: all.

    **Returns:** an iterator of `(index, image)`: the frame number `k` in the video (or the
    position in the sorted list of images) and the image as `cv2.imread` gives it (`(H, W, 3)`
    BGR or `(H, W)` grey).

    **Raises:** `OSError` naming the path when it does not exist or cannot be opened, and
    `ValueError` for a bad `every` or range (at once), or when no frame lies in the range (on
    iterating).
    """
    every = _every(every)
    start, stop = frame_range(frames)
    path = str(path)
    if is_video(path):
        import cv2

        if not Path(path).is_file():
            raise OSError(f"{path}: no such video file")
        capture = cv2.VideoCapture(path)
        if not capture.isOpened():
            raise OSError(f"{path}: cannot open the video (not a format OpenCV's video I/O reads)")
        found = _video_frames(path, capture, start, stop, every)
    else:
        files = _image_files(path)
        if not files:
            raise OSError(f"{path}: no image files (endings {', '.join(IMAGE_SUFFIXES[:6])}, ...)")
        kept = range(start, len(files) if stop is None else min(stop, len(files)), every)
        found = ((k, read_image(files[k])) for k in kept)
    return _nonempty(found, path, frames)


def _nonempty(found, path, frames):
    any_frame = False
    for item in found:
        any_frame = True
        yield item
    if not any_frame:
        where = "" if frames is None else f" in the range {frames!r}"
        raise ValueError(f"{path}: no frames{where}")


def frame_count(path, *, every=1, frames=None) -> int | None:
    """How many frames `read_frames` keeps from a video, from its header (None when unknown);
    for the progress bar only: headers can be off by a few frames."""
    import cv2

    every, (start, stop) = _every(every), frame_range(frames)
    capture = cv2.VideoCapture(str(path))
    try:
        n = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) if capture.isOpened() else 0
    finally:
        capture.release()
    if n <= 0:
        return None
    stop = n if stop is None else min(stop, n)
    return max(0, -(-(stop - start) // every))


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


class Detection(NamedTuple):
    """What `detect_frames` found: one entry per image kept."""

    names: list
    """The image's name: its path, or `video.mp4#k` for frame `k` of a video."""
    images: list
    """The images as read."""
    contours: list
    """For each image the `(N, 2)` outlines in pixels from `detect_spheres` (left to right)."""
    size: tuple | None
    """`(width, height)` of the first image in pixels (None when there was none)."""
    skipped: dict
    """Per video path, the frames left out because no sphere was found in them."""
    duplicates: list
    """`(name, earlier name)` for every image left out as identical to an earlier one."""


def _digest(image: np.ndarray) -> bytes:
    h = hashlib.blake2b(digest_size=16)
    h.update(repr((image.shape, image.dtype.str)).encode())
    h.update(np.ascontiguousarray(image).data)
    return h.digest()


def _sources(paths, every, frames):
    """`(name, image, from_video)` for every still image and every kept video frame, and the
    number of them where it is known (for the progress bar)."""
    total = 0
    for path in paths:
        if is_video(path):
            n = frame_count(path, every=every, frames=frames)
            total = None if n is None or total is None else total + n
        elif total is not None:
            total += 1

    def items():
        for path in paths:
            if is_video(path):
                for k, image in read_frames(path, every=every, frames=frames):
                    yield f"{path}#{k}", image, path
            else:
                yield path, read_image(path), None

    return items(), total


def detect_frames(
    paths,
    *,
    description="detecting spheres",
    same_size=True,
    expected_size=None,
    every=1,
    frames=None,
    log=None,
    drop_duplicates=True,
    **detect_options,
) -> Detection:
    """Read every image and every kept frame of every video and detect its spheres, with a
    progress bar on standard error.

    Video frames with no sphere are skipped (counted in `skipped` and told through `log`); an
    image identical to an earlier one (same pixels: the same photo given twice, or a repeated
    video frame) is left out with a warning, so that it is used once.

    **Arguments:**

    - `paths`: image files and video files (`VIDEO_SUFFIXES`, read by `read_frames`).
    - `same_size`: raise unless all images have the size of the first.
    - `expected_size`: `(width, height)` every image must have (e.g. a camera's), or None.
    - `every`, `frames`: which frames of each video to keep, as for `read_frames`.
    - `log`: a function of one string told each skip (e.g. `print`); None: silent.
    - `drop_duplicates`: leave out images identical to an earlier one (above); False: keep
      them (`duplicates` still lists them).
    - `detect_options`: passed to `jaxcal.detect_spheres` (`max_spheres`, `min_radius`, ...).

    **Returns:** a `Detection`.

    **Raises:** `OSError` for an unreadable image or video; `ValueError` for a size that
    differs from the first image's, a bad frame range, or a video with no frame in it.
    """
    from .detect import detect_spheres

    log = log or (lambda message: None)
    paths = [str(p) for p in paths]
    found = Detection([], [], [], None, {}, [])
    seen = {}
    repeated = {}
    items, total = _sources(paths, every, frames)
    unit = "frame" if any(is_video(p) for p in paths) else "image"
    for name, image, video in progress(items, description, total=total or None, unit=unit):
        h, w = image.shape[:2]
        if expected_size is not None and (w, h) != tuple(expected_size):
            raise ValueError(
                f"{name}: image is {w} x {h} px but the camera is for "
                f"{expected_size[0]} x {expected_size[1]} px images"
            )
        size = found.size
        if size is None:
            found = found._replace(size=(w, h))
            first = name
        elif same_size and (w, h) != size:
            raise ValueError(
                f"{name}: image is {w} x {h} px but {first} is {size[0]} x {size[1]} px; "
                "all images of one camera must have the same size"
            )
        digest = _digest(image)
        if digest in seen:
            found.duplicates.append((name, seen[digest]))
        if digest in seen and drop_duplicates:
            if video is None:
                warnings.warn(
                    f"{name} is the same image as {seen[digest]}: used once", stacklevel=2
                )
            else:
                repeated[video] = repeated.get(video, 0) + 1
            continue
        seen.setdefault(digest, name)
        try:
            outlines = detect_spheres(image, **detect_options)
        except ValueError as error:
            raise ValueError(f"{name}: {error}") from None
        if video is not None and not outlines:
            found.skipped.setdefault(video, []).append(name)
            continue
        found.names.append(name)
        found.images.append(image)
        found.contours.append(outlines)
    for video, names in found.skipped.items():
        log(f"{video}: {len(names)} frame(s) with no sphere skipped")
    for video, n in repeated.items():
        log(f"{video}: {n} frame(s) identical to an earlier image left out")
    return found


def detect_images(
    paths,
    *,
    description="detecting spheres",
    same_size=True,
    expected_size=None,
    **detect_options,
):
    """Read every image (and every frame of every video) and detect its spheres, with a
    progress bar on standard error: `detect_frames` without the names.

    **Arguments:** as for `detect_frames` (`every`, `frames` and `log` included).

    **Returns:** `(images, contours, size)`: the images kept, for each the list of `(N, 2)`
    outlines in pixels from `detect_spheres` (left to right), and `(width, height)` of the
    first image in pixels. Still images come one each (an identical repeat left out); video
    frames with no sphere are left out.

    **Raises:** as `detect_frames`.
    """
    found = detect_frames(
        paths,
        description=description,
        same_size=same_size,
        expected_size=expected_size,
        **detect_options,
    )
    return found.images, found.contours, found.size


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
