"""Morphable models: the module, the built-in synthetic head and loaders for ICT-FaceKit and BFM."""

from .faces import DEFAULT_FREQUENT_EXPRESSIONS, faces_as_they_occur
from .load import MODEL_FORMATS, load_model
from .model import NUM_LANDMARKS, MorphableModel, linear_combination

__all__ = [
           "DEFAULT_FREQUENT_EXPRESSIONS",
           "MODEL_FORMATS",
           "NUM_LANDMARKS",
           "MorphableModel",
           "faces_as_they_occur",
           "linear_combination",
           "load_model",
]
