"""Rendering of Gaussian fields: the CPU reference rasterizer, the gsplat backend, contributions."""
