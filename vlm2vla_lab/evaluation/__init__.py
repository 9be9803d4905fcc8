"""Measuring a policy and what it kept (Sec. 4): closed-loop episodes in the mini-kitchen, their
tables and tests, VQA retention (built-in and through lmms-eval), the policy diagnostic and the
zero-shot transfer ladder. Imports every stage below it.
"""
