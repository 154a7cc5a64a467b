"""Learned place-recognition networks, one file each (``cosplace``, ``eigenplaces``, ``netvlad``,
``megaloc``); their weight loading in ``network``, trunks and pooling layers in ``backbones``."""
