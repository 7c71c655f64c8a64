"""posepipe's stages, one module each; see :mod:`posepipe.core.registry`."""
