"""The command line: `jaxcal calibrate`, `locate`, `demo`, `calibrate-rig`, `study` (see
`jaxcal --help`)."""

from .main import build_parser as build_parser
from .main import main as main
