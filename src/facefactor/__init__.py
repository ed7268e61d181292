"""facefactor: learning 3D face models with disentangled latent spaces.

Identity apart from expression, and each facial part apart from the others, from registered
face meshes. All lengths are millimetres; the vertex order of a mesh file is never changed.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]

__all__ += ["fit", "register_scan"]


def __getattr__(name: str):
    # ``facefactor.fit(model, scan)`` and ``facefactor.register_scan(...)`` without importing torch
    # at ``import facefactor`` (see facefactor.apps.fit and facefactor.apps.register).
    if name == "fit":
        from facefactor.apps.fit import fit

        return fit
    if name == "register_scan":
        from facefactor.apps.register import register_scan

        return register_scan
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
