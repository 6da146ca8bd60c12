"""F/T estimation: frames, bias and tool gravity, filters, the chain from a raw sample to the task wrench."""
