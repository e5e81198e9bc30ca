//! The byte protocol between the trainer and its worker processes, over the worker's stdin and
//! stdout: length-prefixed frames, little-endian numbers, no allocation beyond the frame itself.
//!
//! trainer -> worker: `Reset { seeds }` or `Step { actions, next_seeds }`; closing stdin ends the
//! worker. worker -> trainer: `Batch` (the outcome of either request) or `Failed { message }`.

use std::io::{Read, Write};

use anyhow::{bail, Context, Result};

use super::batch::BatchStep;

const RESET: u8 = 1;
const STEP: u8 = 2;
const BATCH: u8 = 3;
const FAILED: u8 = 4;

/// The largest frame either side accepts (a batch of 64 envs of 11 players is about 650 KB).
const MAX_FRAME: usize = 64 << 20;

/// What the trainer asks of a worker.
#[derive(Clone, Debug, PartialEq)]
pub enum Request {
    /// Start a new episode in every environment of the worker, environment `i` from `seeds[i]`.
    Reset { seeds: Vec<u64> },
    /// One action per controlled player of every environment (`[k, N]`); an environment whose
    /// episode ends starts its next one from `next_seeds[i]`.
    Step { actions: Vec<u8>, next_seeds: Vec<u64> },
}

/// What a worker answers.
#[derive(Clone, Debug, PartialEq)]
pub enum Reply {
    Batch(BatchStep),
    /// The request could not be carried out (a Python exception, with its traceback).
    Failed {
        message: String,
    },
}

pub fn write_request(out: &mut impl Write, request: &Request) -> std::io::Result<()> {
    let mut frame = Frame::default();
    match request {
        Request::Reset { seeds } => {
            frame.u8(RESET);
            frame.u64s(seeds);
        }
        Request::Step { actions, next_seeds } => {
            frame.u8(STEP);
            frame.bytes(actions);
            frame.u64s(next_seeds);
        }
    }
    frame.send(out)
}

pub fn read_request(input: &mut impl Read) -> Result<Option<Request>> {
    let Some(bytes) = read_frame(input)? else { return Ok(None) };
    let mut r = Cursor { bytes: &bytes, at: 0 };
    let request = match r.u8()? {
        RESET => Request::Reset { seeds: r.u64s()? },
        STEP => Request::Step { actions: r.bytes()?.to_vec(), next_seeds: r.u64s()? },
        tag => bail!("unknown request tag {tag}"),
    };
    r.end()?;
    Ok(Some(request))
}

pub fn write_reply(out: &mut impl Write, reply: &Reply) -> std::io::Result<()> {
    let mut frame = Frame::default();
    match reply {
        Reply::Batch(b) => {
            frame.u8(BATCH);
            frame.f32s(&b.obs);
            frame.f32s(&b.reward);
            frame.bytes(&b.done.iter().map(|&d| u8::from(d)).collect::<Vec<_>>());
            frame.f32s(&b.score_reward);
            frame.f32s(&b.final_obs);
        }
        Reply::Failed { message } => {
            frame.u8(FAILED);
            frame.bytes(message.as_bytes());
        }
    }
    frame.send(out)
}

/// Reads one reply; `None` when the worker closed its end (it exited or died).
pub fn read_reply(input: &mut impl Read) -> Result<Option<Reply>> {
    let Some(bytes) = read_frame(input)? else { return Ok(None) };
    let mut r = Cursor { bytes: &bytes, at: 0 };
    let reply = match r.u8()? {
        BATCH => Reply::Batch(BatchStep {
            obs: r.f32s()?,
            reward: r.f32s()?,
            done: r.bytes()?.iter().map(|&d| d != 0).collect(),
            score_reward: r.f32s()?,
            final_obs: r.f32s()?,
        }),
        FAILED => Reply::Failed { message: String::from_utf8_lossy(r.bytes()?).into_owned() },
        tag => bail!("unknown reply tag {tag}"),
    };
    r.end()?;
    Ok(Some(reply))
}

fn read_frame(input: &mut impl Read) -> Result<Option<Vec<u8>>> {
    // A clean end of stream falls between frames; one inside the 4-byte length is a torn frame.
    let mut len = [0u8; 4];
    let mut got = 0;
    while got < len.len() {
        match input.read(&mut len[got..]) {
            Ok(0) if got == 0 => return Ok(None),
            Ok(0) => bail!("the stream ended {got} of 4 bytes into a frame length: a torn frame"),
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e).context("reading a frame length"),
        }
    }
    let len = u32::from_le_bytes(len) as usize;
    if len > MAX_FRAME {
        bail!("frame of {len} bytes is over the {MAX_FRAME}-byte limit: the stream is corrupt");
    }
    let mut bytes = vec![0u8; len];
    input.read_exact(&mut bytes).context("reading a frame (the other side closed mid-frame)")?;
    Ok(Some(bytes))
}

#[derive(Default)]
struct Frame(Vec<u8>);

impl Frame {
    fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    fn len(&mut self, n: usize) {
        self.0.extend_from_slice(&(n as u32).to_le_bytes());
    }
    fn bytes(&mut self, v: &[u8]) {
        self.len(v.len());
        self.0.extend_from_slice(v);
    }
    fn u64s(&mut self, v: &[u64]) {
        self.len(v.len());
        v.iter().for_each(|x| self.0.extend_from_slice(&x.to_le_bytes()));
    }
    fn f32s(&mut self, v: &[f32]) {
        self.len(v.len());
        v.iter().for_each(|x| self.0.extend_from_slice(&x.to_le_bytes()));
    }
    fn send(self, out: &mut impl Write) -> std::io::Result<()> {
        let mut framed = Vec::with_capacity(self.0.len() + 4);
        framed.extend_from_slice(&(self.0.len() as u32).to_le_bytes());
        framed.extend_from_slice(&self.0);
        out.write_all(&framed)?;
        out.flush()
    }
}

struct Cursor<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let Some(end) = self.at.checked_add(n).filter(|&end| end <= self.bytes.len()) else {
            bail!("frame ends early: {n} more bytes wanted at offset {}", self.at);
        };
        let slice = &self.bytes[self.at..end];
        self.at = end;
        Ok(slice)
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    fn len(&mut self) -> Result<usize> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")) as usize)
    }
    fn bytes(&mut self) -> Result<&'a [u8]> {
        let n = self.len()?;
        self.take(n)
    }
    fn u64s(&mut self) -> Result<Vec<u64>> {
        let n = self.len()?;
        Ok(self.take(n * 8)?.chunks_exact(8).map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes"))).collect())
    }
    fn f32s(&mut self) -> Result<Vec<f32>> {
        let n = self.len()?;
        Ok(self.take(n * 4)?.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))).collect())
    }
    fn end(&self) -> Result<()> {
        if self.at != self.bytes.len() {
            bail!("{} unexpected bytes at the end of a frame", self.bytes.len() - self.at);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_and_replies_round_trip() {
        let requests = [
            Request::Reset { seeds: vec![1, u64::MAX, 3] },
            Request::Step { actions: vec![0, 18, 7, 3], next_seeds: vec![9, 10] },
        ];
        let mut wire = Vec::new();
        for r in &requests {
            write_request(&mut wire, r).unwrap();
        }
        let mut input = wire.as_slice();
        for r in &requests {
            assert_eq!(read_request(&mut input).unwrap().as_ref(), Some(r));
        }
        assert_eq!(read_request(&mut input).unwrap(), None, "end of stream is a clean None");

        let batch = BatchStep {
            obs: vec![0.5, -1.0, 2.25, 0.0],
            reward: vec![0.1, 0.2],
            done: vec![true, false],
            score_reward: vec![1.0, 0.0],
            final_obs: vec![3.0, 4.0, 0.0, 0.0],
        };
        let replies = [Reply::Batch(batch), Reply::Failed { message: "Traceback: boom ü".into() }];
        let mut wire = Vec::new();
        for r in &replies {
            write_reply(&mut wire, r).unwrap();
        }
        let mut input = wire.as_slice();
        for r in &replies {
            assert_eq!(read_reply(&mut input).unwrap().as_ref(), Some(r));
        }
    }

    #[test]
    fn torn_and_corrupt_frames_are_errors() {
        let mut wire = Vec::new();
        write_request(&mut wire, &Request::Reset { seeds: vec![1, 2] }).unwrap();
        let torn = &wire[..wire.len() - 3];
        assert!(read_request(&mut &torn[..]).is_err());
        let huge = (u32::MAX).to_le_bytes();
        assert!(read_reply(&mut &huge[..]).unwrap_err().to_string().contains("corrupt"));
        let mut bad_tag = Vec::new();
        Frame(vec![99]).send(&mut bad_tag).unwrap();
        assert!(read_reply(&mut bad_tag.as_slice()).unwrap_err().to_string().contains("tag 99"));
    }

    #[test]
    fn trailing_bytes_and_counts_past_the_frame_are_errors() {
        // A reset with one seed, then two stray bytes inside the same frame.
        let mut trailing = Frame::default();
        trailing.u8(RESET);
        trailing.u64s(&[7]);
        trailing.0.extend_from_slice(&[1, 2]);
        let mut wire = Vec::new();
        trailing.send(&mut wire).unwrap();
        let err = read_request(&mut wire.as_slice()).unwrap_err().to_string();
        assert!(err.contains("2 unexpected bytes"), "{err}");
        // A batch whose observation count claims more floats than the frame holds.
        let mut lying = Frame::default();
        lying.u8(BATCH);
        lying.len(1000);
        lying.0.extend_from_slice(&1.0f32.to_le_bytes());
        let mut wire = Vec::new();
        lying.send(&mut wire).unwrap();
        let err = read_reply(&mut wire.as_slice()).unwrap_err().to_string();
        assert!(err.contains("frame ends early") && err.contains("4000 more bytes"), "{err}");
    }

    #[test]
    fn a_stream_that_ends_inside_a_frame_length_is_a_torn_frame_not_a_clean_end() {
        let mut wire = Vec::new();
        write_request(&mut wire, &Request::Reset { seeds: vec![1, 2] }).unwrap();
        for cut in 1..4 {
            let err = read_request(&mut &wire[..cut]).unwrap_err().to_string();
            assert!(err.contains(&format!("{cut} of 4 bytes")) && err.contains("torn"), "{cut}: {err}");
            let err = read_reply(&mut &wire[..cut]).unwrap_err().to_string();
            assert!(err.contains("torn"), "{cut}: {err}");
        }
        assert_eq!(read_request(&mut &wire[..0]).unwrap(), None, "no byte at all is a clean end");
    }
}
