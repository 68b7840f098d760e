"""File formats: MJCF, OpenSim (.osim, TRC, MOT/STO, setup XML), C3D."""

from .c3d import C3DError, export_opensim, read_c3d
from .mjcf import (
    import_report,
    load_mjcf,
    mjx_external_loads,
    mujoco_external_loads,
    to_mjcf,
)
from .opensim import load_osim, load_osim_with_info, osim_to_world, world_to_osim
from .opensim_files import Table, read_table, read_trc, write_mot, write_sto, write_table, write_trc

__all__ = [
    "C3DError",
    "Table",
    "export_opensim",
    "import_report",
    "load_mjcf",
    "load_osim",
    "load_osim_with_info",
    "mjx_external_loads",
    "mujoco_external_loads",
    "osim_to_world",
    "read_c3d",
    "read_table",
    "read_trc",
    "to_mjcf",
    "world_to_osim",
    "write_mot",
    "write_sto",
    "write_table",
    "write_trc",
]
