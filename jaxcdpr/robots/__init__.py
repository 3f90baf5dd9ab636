"""Robot description files shipped with jaxcdpr (SPEC section 3); load them with ``load_robot``."""
