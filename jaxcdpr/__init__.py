"""jaxcdpr: state estimation of cable-driven parallel robots in JAX."""
