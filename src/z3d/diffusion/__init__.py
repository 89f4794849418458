"""Z3D's diffusion core: pose encoder, DiT denoiser, flow-matching schedule and sampler.

Pure modules, independent of data and backbone. Importing this package does not import
diffusers; :mod:`z3d.diffusion.sampling` does so on first use.
"""

from z3d.diffusion.dit import DIT_PRESETS, ContextCache, DiT, DiTConfig, dit_tiny, dit_vggt_1b
from z3d.diffusion.normalization import TokenStandardizer
from z3d.diffusion.pose_encoder import PoseEncoder, PoseEncoderConfig
from z3d.diffusion.sampling import (
    SOLVER_NAMES,
    SOLVERS,
    get_solver,
    make_scheduler,
    sample_flow,
    sample_tokens,
    solver_nfe,
    steps_for_nfe,
)
from z3d.diffusion.schedules import (
    FlowMatchingConfig,
    add_noise,
    dimension_shift,
    euler_step,
    inference_sigmas,
    sample_training_sigmas,
    shift_sigmas,
    velocity_target,
    x0_from_velocity,
)

__all__ = [
    "DIT_PRESETS",
    "SOLVERS",
    "SOLVER_NAMES",
    "ContextCache",
    "DiT",
    "DiTConfig",
    "FlowMatchingConfig",
    "PoseEncoder",
    "PoseEncoderConfig",
    "TokenStandardizer",
    "add_noise",
    "dimension_shift",
    "dit_tiny",
    "dit_vggt_1b",
    "euler_step",
    "get_solver",
    "inference_sigmas",
    "make_scheduler",
    "sample_flow",
    "sample_tokens",
    "sample_training_sigmas",
    "shift_sigmas",
    "solver_nfe",
    "steps_for_nfe",
    "velocity_target",
    "x0_from_velocity",
]
