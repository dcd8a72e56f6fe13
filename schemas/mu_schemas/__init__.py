"""mu_schemas"""
