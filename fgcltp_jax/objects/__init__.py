"""Objects to touch: analytic indenters now; the procedural library and mesh loader build on them."""
