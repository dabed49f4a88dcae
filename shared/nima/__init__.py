"""Nonlinear Impedance Matching (NIMA): identification on the follower, rendering on the leader.

Thesis §2.3.3 / §3.3.2. Per axis i the tip force is a polynomial of the motion basis
s = (u, u̇, ü) of that axis (no cross-talk, eq. 16):

    f_i = m_i · u*_N,   u*_N = (u, u̇, ü, u², u̇², ü², …, u^N, u̇^N, ü^N)   (eq. 15, 3N terms)

identified over a rolling window (``window_s`` = 0.3 s) by least squares (eq. 17-20) for
N = 1…5, one N chosen per axis and window. IMA is the same code with N fixed to 1.

One concern per module; the choices the thesis leaves open are documented where they are made:

``features``       u*_N, M and the feature scaling
``model``          the identified model, its support, and its evaluation against a motion
``least_squares``  sufficient statistics, the regularised solve for all orders at once
``window``         the rolling-window identifier: contact anchor, order selection, support
``contact``        where a contact begins and ends (both layers use it)
``memory``         the long-memory layer: a bounded, passive force–indentation law per contact
``layers``         the follower's model in one or two layers (``IdentifyConfig.model``)
``change``         whether the leader would feel a new model (what to publish on change)
``render``         the leader's rendering law: gate, staleness fade, force and rate limits
``release``        inferring that the hand let go, for the presence gate

Everything public is importable from ``shared.nima`` itself.
"""

from shared.motion import MotionDefinition
from shared.nima.change import change_felt, laws_differ, perceptibly_different
from shared.nima.features import (
    AXIS_NAMES,
    DEFAULT_FEATURE_SCALE,
    MAX_ORDER,
    N_AXES,
    N_FEATURES,
    N_QUANTITIES,
    PARAM_LIMIT,
    augmented_state,
    block_diagonal_m,
)
from shared.nima.least_squares import SufficientStats, polynomial_ranges, residual_sse, solve_all_orders
from shared.nima.model import AxisModel, ImpedanceModel, evaluate, leader_basis
from shared.nima.release import ReleaseConfig, ReleaseDetector
from shared.nima.render import (
    FeedbackMethod,
    ForceRenderer,
    Gate,
    RenderConfig,
    limit_norm,
    limit_rate,
    smoothstep,
    staleness_fade,
    velocity_gate,
)
from shared.nima.memory import MemoryConfig
from shared.nima.window import IdentifyConfig, Identifier, ModelKind, Selection

__all__ = [
    "AXIS_NAMES", "DEFAULT_FEATURE_SCALE", "MAX_ORDER", "N_AXES", "N_FEATURES", "N_QUANTITIES", "PARAM_LIMIT",
    "AxisModel", "FeedbackMethod", "ForceRenderer", "Gate", "IdentifyConfig", "Identifier", "ImpedanceModel",
    "MemoryConfig", "ModelKind", "MotionDefinition", "ReleaseConfig", "ReleaseDetector", "RenderConfig", "Selection", "SufficientStats",
    "augmented_state", "block_diagonal_m", "evaluate", "leader_basis", "limit_norm", "limit_rate",
    "change_felt", "laws_differ", "perceptibly_different", "polynomial_ranges", "residual_sse", "smoothstep", "solve_all_orders",
    "staleness_fade", "velocity_gate",
]
