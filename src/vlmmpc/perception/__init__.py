"""Perception for the upper layer: the scene encoder S_t and the environment encoder E_t."""
