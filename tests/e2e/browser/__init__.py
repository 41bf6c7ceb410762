"""Browser tests. A package (unlike the other test folders) so that the package-scoped server and
chromium in conftest.py end with this folder's last test instead of the session."""
