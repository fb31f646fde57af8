"""Pretraining: methods (sampler + loss), the configuration and the training engine."""

from .config import PretrainConfig
from .methods import METHODS, Method, get_method, register_method
from .trainer import Pretrainer

__all__ = ["METHODS", "Method", "PretrainConfig", "Pretrainer", "get_method", "register_method"]
