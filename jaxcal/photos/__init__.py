"""From photos to measurements: sphere outlines in images, sphere centres from a calibrated
camera, camera files, reports, and reading images and video frames.

Pixels follow OpenCV (x right, y down, origin at the centre of the top-left pixel).
"""

from .camera_file import Camera as Camera
from .camera_file import load_camera as load_camera
from .camera_file import save_camera as save_camera
from .detect import detect_spheres as detect_spheres
from .frames import detect_frames as detect_frames
from .frames import detect_images as detect_images
from .frames import read_frames as read_frames
from .frames import read_image as read_image
from .frames import stack_contours as stack_contours
from .locate import padded_length as padded_length
from .locate import sphere_centre as sphere_centre
from .locate import sphere_centres as sphere_centres
from .report import write_report as write_report
from .rig_file import Rig as Rig
from .rig_file import RigCamera as RigCamera
from .rig_file import load_rig as load_rig
from .rig_file import save_rig as save_rig
