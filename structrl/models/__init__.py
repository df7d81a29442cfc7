"""Flow decoders and observation encoders behind one contract (`FlowModel`)."""

from structrl.models.base import FlowModel, Observation
from structrl.models.state_flow import FlowModelConfig, TransformerFlow, build_model, model_config_for

__all__ = ["FlowModel", "FlowModelConfig", "Observation", "TransformerFlow", "build_model", "model_config_for"]
