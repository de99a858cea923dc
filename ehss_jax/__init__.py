"""ehss_jax"""
