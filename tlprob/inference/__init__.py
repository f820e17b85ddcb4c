"""Inference: the Pyro generative model, training, forecasting and conditioning on measurements."""
