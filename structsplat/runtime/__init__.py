"""The process around the pipeline: memory allocator, CPU capability, device and dtype choice, progress
reporting, atomic files.

Nothing here knows about Gaussians or cameras. It may import only the standard library, third-party
packages and :mod:`structsplat.errors`; every other package may import it.
"""
