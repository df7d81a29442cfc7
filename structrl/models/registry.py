"""The model registry: a policy family's name -> its config class and its `FlowModel` class.

Everything that builds a flow model (the agent, checkpoints, SFT, `FlowPolicy`, and through them
the inference server and the learners) builds it here, from a family name and a JSON-able config:

    model = build_model("transformer_flow", {"state_dim": 25, "action_dim": 7, ...})

A checkpoint records its model's family beside the config (`family_of(model)`); one without a
family field was written by the small decoder and is read as `DEFAULT_FAMILY`.

The built-in families are the small decoder and the flow VLAs pi0 and pi0.5
(`structrl.models.vla`, one config class, one model class each). A new family (e.g. GR00T) is its
module plus one entry, registered where the module is imported:

    FAMILIES.register("gr00t", ModelFamily(config=Gr00tConfig, model=Gr00tFlow))

Its config is a frozen dataclass built as `Config(**config_dict)` with `to_dict()` giving that
dict back; its model class takes the config as its one argument and implements `FlowModel`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from structrl.models.base import FlowModel
from structrl.models.state_flow import FlowModelConfig, TransformerFlow
from structrl.models.vla import Pi0Config, Pi0Flow, Pi05Flow
from structrl.registry import Registry


@dataclass(frozen=True)
class ModelFamily:
    config: type  # Config(**config_dict); Config.to_dict() -> config_dict
    model: type[FlowModel]  # Model(config)


DEFAULT_FAMILY = "transformer_flow"

FAMILIES: Registry[ModelFamily] = Registry(
    "model family",
    {
        "transformer_flow": ModelFamily(config=FlowModelConfig, model=TransformerFlow),
        "pi0": ModelFamily(config=Pi0Config, model=Pi0Flow),
        "pi05": ModelFamily(config=Pi0Config, model=Pi05Flow),
    },
)


def family_names() -> tuple[str, ...]:
    return FAMILIES.names()


def model_config(family: str, config: dict) -> Any:
    """The family's config object from its JSON form; ValueError for an unknown family or fields."""
    entry = FAMILIES[family]
    try:
        return entry.config(**config)
    except TypeError as e:  # unknown or missing fields
        raise ValueError(f"not a {family} model config: {e}") from None


def build_model(family: str, config: dict | Any) -> FlowModel:
    """A fresh model of `family` from its config (the JSON dict, or the config object itself)."""
    entry = FAMILIES[family]
    if not isinstance(config, entry.config):
        config = model_config(family, config)
    return entry.model(config)


def family_of(model: FlowModel) -> str:
    """The registered family whose model class `model` is an instance of."""
    for name, entry in FAMILIES.items():
        if type(model) is entry.model:
            return name
    raise ValueError(f"{type(model).__name__} is not the model class of a registered family ({family_names()})")
