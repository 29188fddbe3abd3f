"""eomc runtime: loads generated models (no SymPy) and does the numerical work."""

from .model import GeneratedModel, GeneratedModelError, ParameterDomainError, UnknownModelError, available_models, load
from .trim import TrimError, TrimResult, trim

__all__ = ["load", "available_models", "GeneratedModel", "GeneratedModelError", "ParameterDomainError",
           "UnknownModelError", "trim", "TrimError", "TrimResult"]
