"""empc-mj: Ensemble Model Predictive Control for multirotors, with MuJoCo in the loop.

Data flow, one module each: model -> plant -> forecast -> update -> sampling/select ->
controller (one jit-compiled cycle) -> simulate (closed loop) -> record / figures / metrics.
The EMPC update itself is ``empc_mj.update.empc_update``.
"""

__version__ = "0.1.0"
