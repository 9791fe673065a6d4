//! The deterministic instruction encoder (`hash-v1`) shared by the trainer and the runtime.
//!
//! No pretrained language model can be downloaded onto the build machines or the edge box, so the
//! instruction embedding `q ∈ R^D` is a fixed function of the text, computed the same way bit for bit
//! everywhere (no floating-point reductions whose order could differ):
//!
//! 1. ASCII-lowercase; split into words at every character that is not a letter or digit; the
//!    words `then` and `after` and the characters `,` `;` `.` start a new clause.
//! 2. Drop stop words ([`STOP_WORDS`]); map synonyms to one word ([`SYNONYMS`], e.g. `cube → block`,
//!    `place → put`, `basket → bin`); strip a plural `s` from words longer than 3 letters.
//! 3. For each remaining word `w` in clause `c` (0-based, capped at 3) add, with FNV-1a-32 hashes
//!    `h`, the value `±weight` to bucket `h mod D` (sign: bit 31 of `h`): `"w:" + w` (1.0),
//!    `"c<c>:" + w` (1.0), the bigram `"b:" + prev + " " + w` within a clause (0.5), and each
//!    character trigram of `"<" + w + ">"` as `"t:" + tri` (0.25).
//! 4. Divide by the Euclidean norm (if it is non-zero).
//!
//! Rephrasings share their content words and so land near each other; the clause features keep the
//! order of a composite task ("A, then B" differs from "B, then A").

/// Words that carry no task meaning.
pub const STOP_WORDS: &[&str] = &[
    "the", "a", "an", "to", "into", "in", "on", "onto", "of", "and", "please", "it", "up", "over",
    "at", "its", "with", "that", "this", "is", "your", "you", "can", "now", "toward", "towards",
    "inside", "side", "object", "one", "so", "from", "by", "next",
];

/// Synonyms mapped to the word the tasks use.
pub const SYNONYMS: &[(&str, &str)] = &[
    ("cube", "block"),
    ("brick", "block"),
    ("place", "put"),
    ("drop", "put"),
    ("deposit", "put"),
    ("set", "put"),
    ("move", "put"),
    ("carry", "put"),
    ("pick", "put"),
    ("grab", "put"),
    ("take", "put"),
    ("basket", "bin"),
    ("container", "bin"),
    ("bucket", "bin"),
    ("shove", "push"),
    ("slide", "push"),
    ("nudge", "push"),
    ("touch", "reach"),
    ("approach", "reach"),
    ("go", "reach"),
    ("area", "zone"),
    ("target", "zone"),
    ("pad", "zone"),
    ("square", "zone"),
    ("region", "zone"),
    ("leftward", "left"),
    ("rightward", "right"),
];

const MAX_WORD: usize = 24;

/// FNV-1a, 32 bit, over the concatenation of `parts`.
pub fn fnv1a(parts: &[&[u8]]) -> u32 {
    let mut h: u32 = 0x811C_9DC5;
    for part in parts {
        for &b in *part {
            h ^= u32::from(b);
            h = h.wrapping_mul(0x0100_0193);
        }
    }
    h
}

fn add(out: &mut [f32], parts: &[&[u8]], weight: f32) {
    let h = fnv1a(parts);
    let bucket = (h as usize) % out.len();
    out[bucket] += if h & 0x8000_0000 != 0 {
        -weight
    } else {
        weight
    };
}

fn normalise_word(raw: &[u8], buf: &mut [u8; MAX_WORD]) -> Option<usize> {
    if raw.is_empty() || raw.len() > MAX_WORD {
        return None;
    }
    let mut n = raw.len();
    for (d, s) in buf.iter_mut().zip(raw) {
        *d = s.to_ascii_lowercase();
    }
    let word = core::str::from_utf8(&buf[..n]).ok()?;
    if STOP_WORDS.contains(&word) {
        return None;
    }
    if let Some((_, to)) = SYNONYMS.iter().find(|(from, _)| *from == word) {
        n = to.len();
        buf[..n].copy_from_slice(to.as_bytes());
    } else if n > 3 && buf[n - 1] == b's' && buf[n - 2] != b's' {
        n -= 1;
        let stem = core::str::from_utf8(&buf[..n]).ok()?;
        if let Some((_, to)) = SYNONYMS.iter().find(|(from, _)| *from == stem) {
            n = to.len();
            buf[..n].copy_from_slice(to.as_bytes());
        }
    }
    Some(n)
}

/// Encode `text` into `out` (length D), overwriting it. The result has unit norm unless the text
/// has no content words, in which case it is all zeros.
pub fn encode(text: &str, out: &mut [f32]) {
    out.iter_mut().for_each(|v| *v = 0.0);
    if out.is_empty() {
        return;
    }
    let bytes = text.as_bytes();
    let mut clause: u8 = 0;
    let mut prev = [0u8; MAX_WORD];
    let mut prev_len = 0usize;
    let mut i = 0;
    while i < bytes.len() {
        let b = bytes[i];
        if matches!(b, b',' | b';' | b'.') {
            if prev_len > 0 || clause > 0 {
                clause = clause.saturating_add(1);
            }
            prev_len = 0;
            i += 1;
            continue;
        }
        if !b.is_ascii_alphanumeric() {
            i += 1;
            continue;
        }
        let start = i;
        while i < bytes.len() && bytes[i].is_ascii_alphanumeric() {
            i += 1;
        }
        let raw = &bytes[start..i];
        if raw.eq_ignore_ascii_case(b"then") || raw.eq_ignore_ascii_case(b"after") {
            clause = clause.saturating_add(1);
            prev_len = 0;
            continue;
        }
        let mut buf = [0u8; MAX_WORD];
        let Some(n) = normalise_word(raw, &mut buf) else {
            continue;
        };
        let w = &buf[..n];
        let c = [b'0' + clause.min(3)];
        add(out, &[b"w:", w], 1.0);
        add(out, &[b"c", &c, b":", w], 1.0);
        if prev_len > 0 {
            add(out, &[b"b:", &prev[..prev_len], b" ", w], 0.5);
        }
        let mut marked = [0u8; MAX_WORD + 2];
        marked[0] = b'<';
        marked[1..=n].copy_from_slice(w);
        marked[n + 1] = b'>';
        for tri in marked[..n + 2].windows(3) {
            add(out, &[b"t:", tri], 0.25);
        }
        prev[..n].copy_from_slice(w);
        prev_len = n;
    }
    let norm_sq: f32 = out.iter().map(|v| v * v).sum();
    if norm_sq > 0.0 {
        let inv = 1.0 / sqrt(norm_sq);
        out.iter_mut().for_each(|v| *v *= inv);
    }
}

/// Newton iterations for the square root, so the result does not depend on a libm.
fn sqrt(x: f32) -> f32 {
    let mut r = if x > 1.0 { x } else { 1.0 };
    for _ in 0..40 {
        r = 0.5 * (r + x / r);
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    fn enc(t: &str) -> Vec<f32> {
        let mut v = vec![0.0; 128];
        encode(t, &mut v);
        v
    }
    fn cos(a: &[f32], b: &[f32]) -> f32 {
        a.iter().zip(b).map(|(x, y)| x * y).sum()
    }

    #[test]
    fn deterministic_and_unit_norm() {
        let a = enc("Put the red block in the bin");
        assert_eq!(a, enc("Put the red block in the bin"));
        assert!((cos(&a, &a) - 1.0).abs() < 1e-5);
        assert_eq!(enc("the of a"), vec![0.0; 128]);
    }

    #[test]
    fn rephrasings_are_closer_than_other_tasks() {
        let a = enc("put the red block in the bin");
        let b = enc("place the red cube into the basket");
        let other = enc("push the blue block to the left zone");
        assert!(cos(&a, &b) > 0.9, "{}", cos(&a, &b));
        assert!(cos(&a, &other) < 0.5, "{}", cos(&a, &other));
        let red = enc("reach the red block");
        let green = enc("reach the green block");
        assert!(
            cos(&red, &green) < 0.8,
            "colour must matter: {}",
            cos(&red, &green)
        );
    }

    #[test]
    fn order_of_composite_tasks_matters() {
        let ab = enc("put the red block in the bin, then push the blue block left");
        let ba = enc("push the blue block left, then put the red block in the bin");
        assert!(cos(&ab, &ba) < 0.9, "{}", cos(&ab, &ba));
    }

    #[test]
    fn known_hash_values() {
        // FNV-1a test vectors, so a port to another language can check itself.
        assert_eq!(fnv1a(&[b""]), 0x811C_9DC5);
        assert_eq!(fnv1a(&[b"a"]), 0xE40C_292C);
        assert_eq!(fnv1a(&[b"fo", b"obar"]), 0xBF9C_F968);
    }
}
