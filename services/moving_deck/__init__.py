"""moving-deck: the landing platform's motion z_G(t) (eq 22) and lateral motion, with bounds."""
