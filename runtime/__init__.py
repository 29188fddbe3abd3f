"""eomc runtime: loads generated models (no SymPy) and does the numerical work."""

from .model import GeneratedModel, GeneratedModelError, ParameterDomainError, UnknownModelError, available_models, load
from .trim import TrimError, TrimResult
from .trim import trim as trim  # runtime.trim(...) calls the function; the module stays importable as runtime.trim

__all__ = ["load", "available_models", "GeneratedModel", "GeneratedModelError", "ParameterDomainError",
           "UnknownModelError", "TrimError", "TrimResult"]  # trim is documented with its module (same name)
