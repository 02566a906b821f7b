"""flexjax: vibration suppression of elastic-joint robot arms by trajectory optimisation, in JAX.

Implements Cao et al., "Trajectory Modified in Joint Space for Vibration Suppression of
Manipulator" (IEEE Access, 2019) and goes beyond it. The public API is flat: everything a user
needs is importable from ``flexjax``.
"""

__version__ = "0.1.0"

from flexjax.cpu_kernel import simulate_batch_cpu as simulate_batch_cpu
from flexjax.dynamics import Dynamics as Dynamics
from flexjax.dynamics import make_dynamics as make_dynamics
from flexjax.energy import elastic_energy as elastic_energy
from flexjax.energy import static_deflection as static_deflection
from flexjax.energy import vibration_energy as vibration_energy
from flexjax.errors import ConfigError as ConfigError
from flexjax.integrate import GAUSS_LEGENDRE_2 as GAUSS_LEGENDRE_2
from flexjax.integrate import gl2_step as gl2_step
from flexjax.io.config import load_config as load_config
from flexjax.robot import Robot as Robot
from flexjax.robot import export_mjcf as export_mjcf
from flexjax.robot import load_robot as load_robot
from flexjax.rollout import Metrics as Metrics
from flexjax.rollout import Problem as Problem
from flexjax.rollout import Rollout as Rollout
from flexjax.rollout import make_problem as make_problem
from flexjax.rollout import simulate as simulate
from flexjax.trajectory import cycloid_basis as cycloid_basis
from flexjax.trajectory import initial_waypoints as initial_waypoints
from flexjax.trajectory import quintic_basis as quintic_basis
from flexjax.trajectory import spline_basis as spline_basis
