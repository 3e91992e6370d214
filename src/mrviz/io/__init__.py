"""Readers and writers: triangle soup, meshes, volumes, images."""
