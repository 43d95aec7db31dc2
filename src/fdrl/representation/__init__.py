"""Local representation learning of one client (section 3.4.1): E_theta, F_phi, eq 1-8, Gram fingerprints."""
