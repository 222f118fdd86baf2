"""The report page: the same content as Markdown and as one self-contained HTML file."""

from __future__ import annotations

import base64
import html
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["Page"]


@dataclass
class Page:
    """Blocks of a report, rendered to ``report.md`` and ``report.html`` side by side."""

    title: str
    blocks: list[tuple[str, Any]] = field(default_factory=list)

    def heading(self, text: str, level: int = 2) -> None:
        self.blocks.append(("h", (level, text)))

    def para(self, text: str) -> None:
        self.blocks.append(("p", text))

    def bullets(self, items: list[str]) -> None:
        self.blocks.append(("ul", items))

    def table(self, header: list[str], rows: list[list[str]]) -> None:
        self.blocks.append(("table", (header, rows)))

    def image(self, file: str, caption: str) -> None:
        self.blocks.append(("img", (file, caption)))

    def code(self, text: str) -> None:
        self.blocks.append(("code", text))

    # ------------------------------------------------------------------ rendering

    def markdown(self) -> str:
        out = [f"# {self.title}", ""]
        for kind, data in self.blocks:
            if kind == "h":
                level, text = data
                out += [f"{'#' * level} {text}", ""]
            elif kind == "p":
                out += [str(data), ""]
            elif kind == "ul":
                out += [f"- {item}" for item in data] + [""]
            elif kind == "table":
                header, rows = data
                out.append("| " + " | ".join(header) + " |")
                out.append("|" + "---|" * len(header))
                out += ["| " + " | ".join(c.replace("|", "\\|") for c in r) + " |" for r in rows]
                out.append("")
            elif kind == "img":
                file, caption = data
                out += [f"![{caption}]({file})", "", f"*{caption}*", ""]
            elif kind == "code":
                out += ["```", str(data), "```", ""]
        return "\n".join(out)

    def html(self, image_dir: Path) -> str:
        body = [f"<h1>{html.escape(self.title)}</h1>"]
        for kind, data in self.blocks:
            if kind == "h":
                level, text = data
                body.append(f"<h{level}>{_inline(text)}</h{level}>")
            elif kind == "p":
                body.append(f"<p>{_inline(str(data))}</p>")
            elif kind == "ul":
                items = "".join(f"<li>{_inline(i)}</li>" for i in data)
                body.append(f"<ul>{items}</ul>")
            elif kind == "table":
                header, rows = data
                th = "".join(f"<th>{_inline(h)}</th>" for h in header)
                trs = "".join(
                    "<tr>" + "".join(f"<td class='{_cls(c)}'>{_inline(c)}</td>" for c in r) + "</tr>"
                    for r in rows
                )
                body.append(f"<table><thead><tr>{th}</tr></thead><tbody>{trs}</tbody></table>")
            elif kind == "img":
                file, caption = data
                p = image_dir / file
                if p.is_file():
                    b64 = base64.b64encode(p.read_bytes()).decode()
                    body.append(
                        f"<figure><img alt='{html.escape(caption)}' src='data:image/png;base64,{b64}'/>"
                        f"<figcaption>{html.escape(caption)}</figcaption></figure>"
                    )
            elif kind == "code":
                body.append(f"<pre>{html.escape(str(data))}</pre>")
        style = (
            "body{font-family:system-ui,sans-serif;max-width:60rem;margin:2rem auto;padding:0 1rem;line-height:1.45;color:#222}"
            "table{border-collapse:collapse;margin:1rem 0;font-size:.9rem}th,td{border:1px solid #ccc;padding:.3rem .5rem;vertical-align:top}"
            "th{background:#f3f3f3}td.ok{background:#e5f5e5}td.partly{background:#fff5d6}td.no{background:#fbe3e3}"
            "figure{margin:1.5rem 0}img{max-width:100%}figcaption{font-style:italic;color:#555}"
            "pre{background:#f6f6f6;padding:.6rem;overflow-x:auto}"
            "code{background:#f3f3f3;padding:0 .2rem;border-radius:3px;font-size:.9em}"
            "td.inconclusive{background:#eeeeee}td.unsupported{background:#e6ecf7}"
        )
        return (
            f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(self.title)}</title>"
            f"<style>{style}</style></head><body>{''.join(body)}</body></html>\n"
        )

    def write(self, out_dir: Path) -> tuple[Path, Path]:
        md, ht = out_dir / "report.md", out_dir / "report.html"
        md.write_text(self.markdown(), encoding="utf-8")
        ht.write_text(self.html(out_dir), encoding="utf-8")
        return md, ht


_CODE = re.compile(r"`([^`]+)`")


def _inline(text: str) -> str:
    """HTML of one line of Markdown-ish text: escaped, with `code` spans as <code>."""
    return _CODE.sub(lambda m: f"<code>{m.group(1)}</code>", html.escape(text, quote=False))


def _cls(cell: str) -> str:
    return {
        "reproduced": "ok",
        "partly": "partly",
        "not reproduced": "no",
        "inconclusive": "inconclusive",
        "not supported by the stated plant": "unsupported",
    }.get(cell, "")
