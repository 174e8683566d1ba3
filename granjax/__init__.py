"""granjax: the layered granular pile of Andreotti & Douady (Phys. Rev. E 63, 031305, 2001) in JAX."""
