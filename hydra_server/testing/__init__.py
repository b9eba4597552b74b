"""Harness for tests and benchmarks that drive a real server in their own process: a hydra-server
on its own thread (:mod:`.server_thread`), several of them on loopback (:mod:`.fleet`), link
faults between client and server (:mod:`.fault_proxy`), a robot control loop with a tap on its
Drive replies (:mod:`.robot_loop`) and a Drive session losing its server (:mod:`.failover`).

Inside the package, not under tests/, because benchmarks/ runs the scenarios the tests assert
(benchmarks/link_faults.py) and imports the harness as the tests do. A layer above ``serving``
that no other layer imports: the server never runs it.
"""
