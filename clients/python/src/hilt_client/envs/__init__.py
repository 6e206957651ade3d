"""Environments with their teachers, ported from hilt's built-in ones (``src/envs``)."""

from .bubblesort import BubbleSortEnv, BubbleSortTeacher, BubbleSortTeaching

__all__ = ["BubbleSortEnv", "BubbleSortTeacher", "BubbleSortTeaching"]
