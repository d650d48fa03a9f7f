"""SQLite writers take turns in Python; a turn is given back from whichever thread returns the
connection (FastAPI writes on one threadpool thread and commits on another)."""

from __future__ import annotations

import threading

from sqlalchemy import text

from app.storage.db import Database, _WriterTurn


def test_a_turn_taken_on_one_thread_is_given_back_on_another(tmp_path):
    db = Database(f"sqlite:///{tmp_path / 'turns.db'}")
    try:
        with db.engine.begin() as c:
            c.execute(text("CREATE TABLE t (x INTEGER)"))
        session = db.sessions()
        wrote, finish = threading.Event(), threading.Event()

        def write_and_stay():  # a threadpool thread lives on after its work (and keeps its ident)
            session.execute(text("INSERT INTO t VALUES (1)"))
            wrote.set()
            finish.wait(20)

        writer = threading.Thread(target=write_and_stay)
        writer.start()
        assert wrote.wait(10)
        closer = threading.Thread(target=lambda: (session.commit(), session.close()))
        closer.start()
        closer.join()
        done = threading.Event()

        def next_writer():
            with db.engine.begin() as c:
                c.execute(text("INSERT INTO t VALUES (2)"))
            done.set()

        threading.Thread(target=next_writer, daemon=True).start()
        assert done.wait(10), "the next writer waits for a turn that was never given back"
        finish.set()
        writer.join()
        with db.engine.connect() as c:
            assert c.scalar(text("SELECT count(*) FROM t")) == 2
    finally:
        db.dispose()


def test_one_thread_may_hold_two_turns_and_a_leaked_turn_expires():
    turn = _WriterTurn(wait_s=0.2)
    turn.take()
    turn.take()  # the same thread, a second connection: no self-deadlock
    other = threading.Thread(target=turn.take)  # a leaked pair: the other thread goes ahead after 0.2 s
    other.start()
    other.join(5)
    assert not other.is_alive()
