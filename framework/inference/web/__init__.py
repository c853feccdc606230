"""The browser path of a call: a baked avatar as a web package (``package``), signed with its
owner's consent (``provenance``), rendered by the receiver's page (``page/``), driven by small
MACed code packets (``packets``) through the ``relay``, a table of them served by ``server``."""
