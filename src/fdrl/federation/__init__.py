"""Federated representation pretraining (section 3.4.2): aggregation core, methods, engines."""
