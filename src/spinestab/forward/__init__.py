"""Forward dynamics driven by feed-forward activations and delayed spindle reflexes under
perturbations: the reflex law, perturbation pulses, the integrator (numpy reference and the
compiled kernels), single runs, batched sweeps and their error measures."""
