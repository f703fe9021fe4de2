"""Front-ends built on ``ngm_client``: ``ngm-replay`` streams datasets with simulated SLAM events.

Imports only ``ngm_client``, ``ngm_schemas`` and the torch-free ``ngm_service.datasets`` /
``ngm_service.eval`` leaves.
"""
