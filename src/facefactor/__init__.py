"""facefactor: learning 3D face models with disentangled latent spaces.

Identity apart from expression, and each facial part apart from the others, from registered
face meshes. All lengths are millimetres; the vertex order of a mesh file is never changed.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
