"""mu_client"""
