"""canflock.host: tooling for the machine the rig runs on, not for the rig itself.

``vm``: a virtme-ng VM with SocketCAN for kernels without CAN (``canflock vcan-vm``);
``netns``: network namespaces joined by veth pairs, several hosts on one machine
(``python -m canflock.host.netns``).
"""
