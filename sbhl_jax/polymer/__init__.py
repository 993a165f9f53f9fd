"""The single-polymer physics: the worm-like-chain force law, the populations of
polymers with sacrificial bonds and hidden length, their Bell kinetics, the loading
protocols, the step-size control every solver shares, and the pull of a bundle."""
