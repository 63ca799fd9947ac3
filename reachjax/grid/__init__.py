"""Grid ground truth with hj-reachability: the solver, the grid tube as a value function, and
metrics of a learned tube against it.
"""

from reachjax.grid.metrics import SliceTruth as SliceTruth
from reachjax.grid.metrics import TrulyUnsafe as TrulyUnsafe
from reachjax.grid.metrics import TubeMetrics as TubeMetrics
from reachjax.grid.metrics import brt_metrics as brt_metrics
from reachjax.grid.metrics import compare as compare
from reachjax.grid.metrics import grid_brt_agreement as grid_brt_agreement
from reachjax.grid.metrics import grid_values_at as grid_values_at
from reachjax.grid.metrics import truly_unsafe_fraction as truly_unsafe_fraction
from reachjax.grid.metrics import tube_truth_check as tube_truth_check
from reachjax.grid.solve import GroundTruth as GroundTruth
from reachjax.grid.solve import Resolution as Resolution
from reachjax.grid.solve import load_ground_truth as load_ground_truth
from reachjax.grid.solve import save_ground_truth as save_ground_truth
from reachjax.grid.solve import solve_ground_truth as solve_ground_truth
from reachjax.grid.solve import solve_tube as solve_tube
from reachjax.grid.value import GridInterpolant as GridInterpolant
from reachjax.grid.value import grid_value_function as grid_value_function
from reachjax.grid.value import tube_value_function as tube_value_function
