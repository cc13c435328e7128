"""The FTVP network: ResNet-18 encoder, front-to-top view projection modules, decoder."""

from hdmap.model.config import InputConfig, ModelConfig, load_model_config
from hdmap.model.ftvp import FTVP, FTVPOutput

__all__ = ["FTVP", "FTVPOutput", "InputConfig", "ModelConfig", "load_model_config"]
