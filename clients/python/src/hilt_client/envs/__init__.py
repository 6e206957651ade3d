"""Environments with their teachers, ported from hilt's built-in ones: one submodule each
(``hilt_client.envs.bubblesort``)."""
