"""Test harnesses, importable by the tests and the scripts that run their full forms.

* ``crash_loop``: ``kill -9`` of the real server and controller mid-session, and the checks
  after every round (``scripts/crash_loop.py``, ``tests/test_crash.py``);
* ``load``: tablets, dashboards and the recording controller at once
  (``scripts/load_test.py``, ``tests/test_load.py``);
* ``naoqi_stand_in``: a NAOqi robot served over the real qi protocol in its own process
  (``tests/test_naoqi.py``);
* ``episodes``: synthetic episodes in the published array layout, with known phase boundaries
  and speeds, for unit tests that need an episode but not the published data set.
"""
