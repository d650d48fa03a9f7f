"""Packaging beyond what pyproject.toml can say: the dashboard (``static/``) and the migrations
(``migrations/``) live at the top of the checkout but ship inside the package, as ``app/static``
and ``app/migrations``, so a wheel install serves the dashboard and migrates (``app.resources``
finds them in either place)."""

from setuptools import find_packages, setup

setup(
    packages=find_packages(include=["app*"]) + ["app.static", "app.migrations", "app.migrations.versions"],
    package_dir={"app.static": "static", "app.migrations": "migrations",
                 "app.migrations.versions": "migrations/versions"},
    package_data={"app": ["py.typed", "**/*.json"], "app.static": ["*"], "app.migrations": ["*.py", "*.mako"],
                  "app.migrations.versions": ["*.py"]},
)
