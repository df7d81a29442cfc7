"""Flow decoders and observation encoders behind one contract (`FlowModel`), built by family name
through the model registry (`build_model`)."""

from structrl.models.base import FlowModel, Observation
from structrl.models.registry import DEFAULT_FAMILY, FAMILIES, ModelFamily, build_model, family_of
from structrl.models.state_flow import FlowModelConfig, TransformerFlow

__all__ = [
    "DEFAULT_FAMILY",
    "FAMILIES",
    "FlowModel",
    "FlowModelConfig",
    "ModelFamily",
    "Observation",
    "TransformerFlow",
    "build_model",
    "family_of",
]
