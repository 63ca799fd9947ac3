"""Reachability systems, one per module (the base classes, the shipped systems) and the
by-name registry (``reachjax.systems.registry``: names, import paths, entry points)."""

from reachjax.systems.air3d import Air3D as Air3D
from reachjax.systems.base import System as System
from reachjax.systems.base import smooth_norm as smooth_norm
from reachjax.systems.base import wrap_angle as wrap_angle
from reachjax.systems.control_affine import ControlAffineSystem as ControlAffineSystem
from reachjax.systems.control_affine import SystemCheck as SystemCheck
from reachjax.systems.control_affine import SystemCheckError as SystemCheckError
from reachjax.systems.control_affine import check_system as check_system
from reachjax.systems.dubins3d import Dubins3D as Dubins3D
from reachjax.systems.dubins3d_wind import Dubins3DWind as Dubins3DWind
from reachjax.systems.dubins_pair import DubinsPair as DubinsPair
from reachjax.systems.multivehicle import MultiVehicle as MultiVehicle
from reachjax.systems.registry import DYNAMICS_REVISION as DYNAMICS_REVISION
from reachjax.systems.registry import ENTRY_POINT_GROUP as ENTRY_POINT_GROUP
from reachjax.systems.registry import SHIPPED_SYSTEMS as SHIPPED_SYSTEMS
from reachjax.systems.registry import SYSTEMS as SYSTEMS
from reachjax.systems.registry import UntrustedImportError as UntrustedImportError
from reachjax.systems.registry import allow_recorded_imports as allow_recorded_imports
from reachjax.systems.registry import import_path as import_path
from reachjax.systems.registry import import_system_class as import_system_class
from reachjax.systems.registry import installed_system_names as installed_system_names
from reachjax.systems.registry import is_shipped as is_shipped
from reachjax.systems.registry import make_system as make_system
from reachjax.systems.registry import recorded_system_class as recorded_system_class
from reachjax.systems.registry import register_system as register_system
from reachjax.systems.registry import system_class as system_class
from reachjax.systems.registry import system_from_dict as system_from_dict
from reachjax.systems.registry import system_identity as system_identity
from reachjax.systems.registry import system_to_dict as system_to_dict
from reachjax.systems.registry import unknown_system_message as unknown_system_message
from reachjax.systems.rocket_landing import RocketLanding as RocketLanding
from reachjax.systems.rocket_landing_nogo import RocketLandingNoGo as RocketLandingNoGo
