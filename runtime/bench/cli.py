def add_parser(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks")
    p.set_defaults(func=lambda args: 0)
