"""mu_service"""
