"""Zenoh transport of the service: decode, validate, hand to the engine, encode replies.

Import the submodules (``server``, ``session``, ``convert``, ``errors``) directly; this package
``__init__`` stays free of zenoh so that ``ngm_service.config`` can compose ``transport.config``.
"""
